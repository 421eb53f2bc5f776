"""Estimator model files: a plain `.npz` archive, never a pickle.

Format `scarab-model`, version 1: a canonical JSON `__meta__`, a sha256 `__checksum__` over
the meta and every array, and the model's finite numeric arrays. Loading never unpickles
(`np.load(..., allow_pickle=False)`), and any damage, foreign archive, missing or misshapen
array, NaN or wrong checksum becomes a `ModelFormatError` naming the file. The checksum detects
corruption and careless edits; it is not a signature against a deliberate forger.

Layout: docs/design/model-files.md.
"""
from __future__ import annotations

import hashlib
import io
import json
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from hal import files

FORMAT = "scarab-model"
VERSION = 1
META_KEY = "__meta__"
CHECKSUM_KEY = "__checksum__"
MAX_FILE_BYTES = 256 * 1024 * 1024  # far above any model we make; refuses absurd inputs early
_DTYPES = {"<f8", "<i8", "|b1"}
_ZIP_MAGIC = b"PK\x03\x04"
# The values of provenance["levels_source"]: where a model's decision levels came from.
#   robot-air-swings      swings in the air recorded on the robot itself (scarabd calibrate, and
#                         `scarab calibrate` on the log it wrote)
#   log-air-swings        swings in the air of a log from elsewhere (`scarab calibrate`)
#   log-holdout           held-out windows of the training log (`scarab train`, the default)
#   simulated-air-swings  swings in the air simulated on our world's block (`scarab train --air-swings N`)
PROVENANCE_SOURCES = ("robot-air-swings", "log-air-swings", "log-holdout", "simulated-air-swings")


class ModelFormatError(ValueError):
    """A file that is not a usable scarab model; the message names the file and the problem."""


@dataclass(frozen=True)
class StoredModel:
    kind: str
    history: int
    joints: tuple[str, ...]
    leg: str | None
    data_sha256: str | None
    training: dict[str, Any]
    params: dict[str, Any]
    libraries: dict[str, str]
    arrays: dict[str, np.ndarray] = field(repr=False)
    # Where the model's parts came from, e.g. {"levels_source": "robot-air-swings", "date": ...}
    # (docs/design/model-files.md, "Provenance"); {} for a file written before the key existed.
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def levels_source(self) -> str | None:
        """Where the decision levels came from (PROVENANCE_SOURCES), None if the file does not say."""
        source = self.provenance.get("levels_source")
        return source if isinstance(source, str) else None

    def array(self, name: str, shape: tuple[int | None, ...], where: str = "model") -> np.ndarray:
        """The named array, checked against `shape` (None = any size on that axis)."""
        if name not in self.arrays:
            raise ModelFormatError(f"{where}: array {name!r} missing for a {self.kind!r} model")
        a = self.arrays[name]
        if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ModelFormatError(f"{where}: array {name!r} has shape {a.shape}, expected {want}")
        return a


def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "numpy": np.__version__}
    sklearn = sys.modules.get("sklearn")  # training loaded it; prediction (the robot) needs none
    if sklearn is not None:
        versions["scikit-learn"] = sklearn.__version__
    return versions


def _canonical(meta: Mapping[str, Any]) -> bytes:
    return json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _checksum(meta_json: bytes, arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256(FORMAT.encode() + b"\0" + meta_json)
    for name in sorted(arrays):
        a = arrays[name]
        h.update(f"\0{name}\0{a.dtype.str}\0{list(a.shape)}\0".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _normalise(name: str, a) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind == "f":
        a = a.astype("<f8")
    elif a.dtype.kind in "iu":
        a = a.astype("<i8")
    elif a.dtype.kind == "b":
        a = a.astype("|b1")
    else:
        raise ValueError(f"array {name!r}: dtype {a.dtype} is not numeric")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"array {name!r} holds non-finite values")
    return np.ascontiguousarray(a)


def save_model(
    path: str | Path,
    *,
    kind: str,
    arrays: Mapping[str, Any],
    joints: tuple[str, ...],
    history: int,
    leg: str | None = None,
    data_sha256: str | None = None,
    training: Mapping[str, Any] | None = None,
    params: Mapping[str, Any] | None = None,
    provenance: Mapping[str, Any] | None = None,
    libraries: Mapping[str, str] | None = None,
) -> None:
    """Write a model atomically (hal.files: a temporary file beside it, fsynced, renamed; the
    permissions open() would give). provenance: where its parts came from (`levels_source` one
    of PROVENANCE_SOURCES, when given); written only when given, so a model without one reads
    back as before. libraries: the versions that made it (default: this process's; a file
    rewritten with its parameters unchanged keeps the ones it was made with)."""
    arrays = {name: _normalise(name, a) for name, a in arrays.items()}
    for name in arrays:
        if name.startswith("__") or "/" in name or not name:
            raise ValueError(f"array name {name!r} is reserved or invalid")
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "kind": str(kind),
        "history": int(history),
        "joints": list(joints),
        "leg": leg,
        "data_sha256": data_sha256,
        "training": dict(training or {}),
        "params": dict(params or {}),
        "libraries": dict(library_versions() if libraries is None else libraries),
        "arrays": {n: {"dtype": a.dtype.str, "shape": list(a.shape)} for n, a in sorted(arrays.items())},
    }
    if provenance is not None:
        provenance = dict(provenance)
        source = provenance.get("levels_source")
        if source is not None and source not in PROVENANCE_SOURCES:
            raise ValueError(f"provenance: levels_source {source!r} is not one of {', '.join(PROVENANCE_SOURCES)}")
        meta["provenance"] = provenance
    meta_json = _canonical(meta)
    checksum = _checksum(meta_json, arrays)
    payload = {
        META_KEY: np.frombuffer(meta_json, dtype=np.uint8),
        CHECKSUM_KEY: np.frombuffer(checksum.encode(), dtype=np.uint8),
        **arrays,
    }
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{path}: directory {path.parent} does not exist")
    with files.atomic_open(path) as f:  # whole or not at all, fsynced (hal.files)
        np.savez(f, **payload)


def load_model(path: str | Path, kind: str | None = None) -> StoredModel:
    """Read and verify a model file; `kind` (if given) must match the stored kind."""
    where = str(path)
    try:
        data = Path(path).read_bytes() if Path(path).stat().st_size <= MAX_FILE_BYTES else None
    except OSError as exc:
        raise ModelFormatError(f"{where}: cannot read: {exc.strerror or exc}") from None
    if data is None:
        raise ModelFormatError(f"{where}: larger than {MAX_FILE_BYTES} bytes; not a scarab model")
    return parse_model(data, where, kind)


def parse_model(data: bytes, where: str = "model", kind: str | None = None) -> StoredModel:
    """Verify and decode the bytes of a model file (pure; `load_model` reads the file)."""
    if not data.startswith(_ZIP_MAGIC):
        what = "a pickle" if data[:1] == b"\x80" else "not an .npz archive"
        raise ModelFormatError(f"{where}: not a {FORMAT} file ({what}); refusing to load it")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            names = list(npz.files)
            if META_KEY not in names or CHECKSUM_KEY not in names:
                raise ModelFormatError(f"{where}: not a {FORMAT} file (an .npz without {META_KEY}/{CHECKSUM_KEY})")
            raw = {n: npz[n] for n in names}
    except ModelFormatError:
        raise
    except Exception as exc:  # any failure to decode means a damaged or foreign file
        raise ModelFormatError(f"{where}: damaged or foreign model file: {exc}") from None

    meta_arr, sum_arr = raw.pop(META_KEY), raw.pop(CHECKSUM_KEY)
    if meta_arr.dtype != np.uint8 or meta_arr.ndim != 1 or sum_arr.dtype != np.uint8 or sum_arr.shape != (64,):
        raise ModelFormatError(f"{where}: malformed {META_KEY}/{CHECKSUM_KEY} entries")
    meta_json = meta_arr.tobytes()
    try:
        meta = json.loads(meta_json.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFormatError(f"{where}: metadata is not valid JSON: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFormatError(f"{where}: not a {FORMAT} file (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("version") != VERSION:
        raise ModelFormatError(f"{where}: {FORMAT} version {meta.get('version')!r} is not supported (this reader: {VERSION})")
    for name, a in raw.items():
        if a.dtype.str not in _DTYPES:
            raise ModelFormatError(f"{where}: array {name!r} has dtype {a.dtype.str}, not a model dtype")
    if _checksum(meta_json, raw) != sum_arr.tobytes().decode("ascii", "replace"):
        raise ModelFormatError(f"{where}: checksum mismatch: the file was modified or damaged")

    manifest = meta.get("arrays")
    if not isinstance(manifest, dict) or set(manifest) != set(raw):
        raise ModelFormatError(f"{where}: arrays {sorted(raw)} do not match the manifest")
    for name, a in raw.items():
        spec = manifest[name]
        if not isinstance(spec, dict) or spec.get("dtype") != a.dtype.str or spec.get("shape") != list(a.shape):
            raise ModelFormatError(f"{where}: array {name!r} does not match its manifest entry")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise ModelFormatError(f"{where}: array {name!r} holds NaN or infinite values")
    try:
        stored = StoredModel(
            kind=_typed(meta, "kind", str),
            history=_typed(meta, "history", int),
            joints=tuple(_typed(meta, "joints", list)),
            leg=meta.get("leg"),
            data_sha256=meta.get("data_sha256"),
            training=_typed(meta, "training", dict),
            params=_typed(meta, "params", dict),
            libraries=_typed(meta, "libraries", dict),
            arrays=raw,
            provenance=_typed(meta, "provenance", dict) if "provenance" in meta else {},
        )
    except (KeyError, TypeError) as exc:
        raise ModelFormatError(f"{where}: metadata {exc.args[0]}") from None
    if stored.history < 0 or not stored.joints or not all(isinstance(j, str) for j in stored.joints):
        raise ModelFormatError(f"{where}: metadata has an invalid history or joint list")
    if stored.leg is not None and not isinstance(stored.leg, str):
        raise ModelFormatError(f"{where}: metadata leg {stored.leg!r} is not a leg name")
    if kind is not None:
        require_kind(stored, kind, where)
    return stored


def require_kind(stored: StoredModel, kind: str | tuple[str, ...], where: str = "model",
                 family: str | None = None) -> None:
    """Refuse a stored model of another kind: `kind` one name, or a tuple of the kinds a
    `family` of models shares (e.g. the regressors). The one kind check of every model class."""
    kinds = (kind,) if isinstance(kind, str) else tuple(kind)
    if stored.kind in kinds:
        return
    wanted = repr(kinds[0]) if family is None else f"a {family} ({', '.join(kinds)})"
    raise ModelFormatError(f"{where}: holds a {stored.kind!r} model, not {wanted}")


def _typed(meta: dict, key: str, typ: type):
    if key not in meta:
        raise KeyError(f"lacks {key!r}")
    value = meta[key]
    if not isinstance(value, typ) or (typ is int and isinstance(value, bool)):
        raise TypeError(f"{key!r} should be {typ.__name__}, got {type(value).__name__}")
    return value
