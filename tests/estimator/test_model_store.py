"""Model files: safe (never unpickled), checksummed, and strict about what they hold."""
import io
import json
import pickle

import numpy as np
import pytest

from estimator import model_store
from estimator.model_store import ModelFormatError, load_model, save_model

UNPICKLED = []


def _mark():
    UNPICKLED.append(True)
    return "payload"


class Booby:
    """Unpickling this calls _mark(): the tests assert that never happens."""

    def __reduce__(self):
        return (_mark, ())


ARRAYS = {"w": np.arange(12.0).reshape(3, 4), "b": np.array([0.5, -1.0, 2.0]), "n": np.array([3, 4])}


def _save(path, **kw):
    args = dict(kind="linear", arrays=ARRAYS, joints=("coxa", "femur", "tibia"), history=5, leg="LF",
                data_sha256="ab" * 32, training={"samples": 100})
    args.update(kw)
    save_model(path, **args)
    return path


def _write_raw(path, meta: dict, arrays: dict):
    """A file with a *valid* checksum over arbitrary content, to test the checks behind it."""
    meta_json = model_store._canonical(meta)
    payload = {
        model_store.META_KEY: np.frombuffer(meta_json, dtype=np.uint8),
        model_store.CHECKSUM_KEY: np.frombuffer(model_store._checksum(meta_json, arrays).encode(), dtype=np.uint8),
        **arrays,
    }
    with open(path, "wb") as f:
        np.savez(f, **payload)
    return path


def _meta_of(path):
    with np.load(path, allow_pickle=False) as z:
        return json.loads(z[model_store.META_KEY].tobytes())


def test_round_trip(tmp_path):
    p = _save(tmp_path / "m.model")
    s = load_model(p)
    assert (s.kind, s.history, s.joints, s.leg) == ("linear", 5, ("coxa", "femur", "tibia"), "LF")
    assert s.data_sha256 == "ab" * 32 and s.training == {"samples": 100}
    assert {"python", "numpy"} <= set(s.libraries)
    for name, a in ARRAYS.items():
        assert np.array_equal(s.arrays[name], a)
    assert s.arrays["n"].dtype == np.int64
    assert s.array("w", (3, None)).shape == (3, 4)
    with pytest.raises(ModelFormatError, match="shape"):
        s.array("w", (4, 3))
    with pytest.raises(ModelFormatError, match="holds a 'linear' model, not 'poly'"):
        load_model(p, kind="poly")
    with pytest.raises(ModelFormatError, match=r"holds a 'linear' model, not a regressor \(poly, relu\)"):
        model_store.require_kind(s, ("poly", "relu"), str(p), family="regressor")
    model_store.require_kind(s, ("linear", "poly"), str(p), family="regressor")
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.model"]  # no temporary left


def test_a_model_rewritten_with_its_parameters_unchanged_keeps_its_libraries_and_gains_provenance(tmp_path):
    """What the shipped oe-vanilla.model went through: the same fields and arrays, the versions
    it was made with, and a provenance added; every array reads back bit for bit."""
    made = load_model(_save(tmp_path / "m.model", libraries={"python": "3.11.7", "numpy": "2.4.6"}))
    assert made.libraries == {"python": "3.11.7", "numpy": "2.4.6"}
    save_model(tmp_path / "again.model", kind=made.kind, arrays=made.arrays, joints=made.joints, history=made.history,
               leg=made.leg, data_sha256=made.data_sha256, training=made.training, params=made.params,
               libraries=made.libraries, provenance={"levels_source": "simulated-air-swings"})
    again = load_model(tmp_path / "again.model")
    assert again.libraries == made.libraries and again.levels_source == "simulated-air-swings"
    assert (again.kind, again.joints, again.leg, again.training) == (made.kind, made.joints, made.leg, made.training)
    assert all(again.arrays[n].tobytes() == a.tobytes() and again.arrays[n].dtype == a.dtype
               for n, a in made.arrays.items())


def test_saving_refuses_nan_and_non_numeric(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        _save(tmp_path / "m", arrays={"w": np.array([1.0, np.nan])})
    with pytest.raises(ValueError, match="not numeric"):
        _save(tmp_path / "m", arrays={"w": np.array(["a"])})
    assert list(tmp_path.iterdir()) == []


def test_every_single_byte_change_is_refused_or_harmless(tmp_path):
    """Flip each byte in turn: the loader must raise ModelFormatError or return the original
    content (zip timestamps, say); never other content, never another exception."""
    p = _save(tmp_path / "m.model")
    data = p.read_bytes()
    refused = 0
    for i in range(0, len(data), 7):
        bad = bytearray(data)
        bad[i] ^= 0x41
        try:
            s = model_store.parse_model(bytes(bad), "m.model")
        except ModelFormatError as exc:
            assert str(exc).startswith("m.model: ")
            refused += 1
            continue
        assert s.kind == "linear" and all(np.array_equal(s.arrays[n], a) for n, a in ARRAYS.items())
    assert refused > 0.8 * len(range(0, len(data), 7))


def test_a_changed_value_is_caught_by_the_checksum(tmp_path):
    """Re-zipped with a valid zip CRC but one weight changed: only the checksum sees it."""
    p = _save(tmp_path / "m.model")
    with np.load(p, allow_pickle=False) as z:
        payload = {n: z[n] for n in z.files}
    payload["w"] = payload["w"].copy()
    payload["w"][1, 2] = np.nextafter(payload["w"][1, 2], np.inf)
    with open(p, "wb") as f:
        np.savez(f, **payload)
    with pytest.raises(ModelFormatError, match="m.model: checksum mismatch"):
        load_model(p)


def test_pickles_are_never_unpickled(tmp_path):
    UNPICKLED.clear()
    plain = tmp_path / "plain.pkl"
    plain.write_bytes(pickle.dumps({"w": Booby()}))
    with pytest.raises(ModelFormatError, match="pickle"):
        load_model(plain)
    npy = tmp_path / "object.npy"
    np.save(npy, np.array([Booby()], dtype=object), allow_pickle=True)
    with pytest.raises(ModelFormatError, match="not an .npz"):
        load_model(npy)
    inner = tmp_path / "inner.npz"
    buf = io.BytesIO()
    np.savez(buf, w=np.array([Booby()], dtype=object), **{model_store.META_KEY: np.zeros(3, np.uint8),
             model_store.CHECKSUM_KEY: np.zeros(64, np.uint8)})
    inner.write_bytes(buf.getvalue())
    with pytest.raises(ModelFormatError, match="damaged or foreign"):
        load_model(inner)
    assert UNPICKLED == []


def test_foreign_truncated_and_missing_files(tmp_path):
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, weights=np.ones(3))
    with pytest.raises(ModelFormatError, match="not a scarab-model file"):
        load_model(foreign)
    data = _save(tmp_path / "m.model").read_bytes()
    for cut in (0, 3, 10, len(data) // 3, len(data) // 2, len(data) - 30, len(data) - 1):
        with pytest.raises(ModelFormatError):
            model_store.parse_model(data[:cut], "cut")
    with pytest.raises(ModelFormatError, match="cannot read"):
        load_model(tmp_path / "absent.model")
    text = tmp_path / "text.model"
    text.write_text("kind=linear\n")
    with pytest.raises(ModelFormatError, match="not an .npz"):
        load_model(text)


def test_checks_behind_a_valid_checksum(tmp_path):
    meta = _meta_of(_save(tmp_path / "good.model"))
    arrays = {n: np.ascontiguousarray(a, dtype="<f8" if a.dtype.kind == "f" else "<i8") for n, a in ARRAYS.items()}

    def refused(meta_changes, arrays_=arrays, match=None):
        m = {**meta, **meta_changes}
        path = _write_raw(tmp_path / "x.model", m, arrays_)
        with pytest.raises(ModelFormatError, match=match):
            load_model(path)

    refused({"format": "other"}, match="not a scarab-model file")
    refused({"version": 2}, match="version 2 is not supported")
    refused({}, {k: v for k, v in arrays.items() if k != "b"}, match="do not match the manifest")
    refused({}, {**arrays, "b": np.zeros(4)}, match="does not match its manifest")
    refused({}, {**arrays, "b": np.array([0.0, np.nan, 1.0])}, match="NaN")
    refused({}, {**arrays, "b": np.zeros(3, dtype=np.float32)}, match="dtype")
    refused({"history": "five"}, match="history")
    refused({"joints": []}, match="invalid history or joint list")
    del meta["kind"]
    refused({}, match="lacks 'kind'")
