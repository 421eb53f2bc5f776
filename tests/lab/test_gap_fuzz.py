"""Fuzz of `scarab gap` (issue 15 item 8): hypothesis-made logs (random lengths, wild but
finite values, spikes, constant signals, tiny logs, time gaps, odd headers) and bench-plant
TOMLs (random valid numbers, or invalid ones) go into the CLI or the diagnosis, and each
either gives a result whose numbers are all finite, or one clear line: exit 2, one line on
stderr, no traceback, no output file. Derandomised and small (about 40 s here) so it runs
with the unit tests; raise max_examples locally to search harder."""
from __future__ import annotations

import contextlib
import io
import json
import math
import tomllib

import numpy as np
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from gap_synth import PLANT_TOML
from lab.cli.toolbox import main as scarab_main
from lab.gap.checks import GapInputError
from lab.gap.diagnose import diagnose
from lab.gap.leg_plant import LegPlant
from lab.gap.outliers import spikes_1d
from lab.logio import JointLog

FUZZ = settings(deadline=None, derandomize=True, database=None, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
WILD = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def _finite(x, where="result") -> None:
    """Every number in a JSON-like tree is finite."""
    if isinstance(x, dict):
        for k, v in x.items():
            _finite(v, f"{where}.{k}")
    elif isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            _finite(v, f"{where}[{i}]")
    elif isinstance(x, float):
        assert math.isfinite(x), where


@st.composite
def signals(draw, n: int, plausible: bool = False):
    """One joint's commanded and measured motion: a kind of signal (plausible: one that moves,
    within a few radians), then spikes on top."""
    kinds = ["sine", "walk", "steps", "wild"] + ([] if plausible else ["constant"])
    kind = draw(st.sampled_from(kinds))
    amps = [0.5, 0.05, 2.0] + ([] if plausible else [1e-3, 50.0, 1e-6, 1e3])
    amp = draw(st.sampled_from(amps))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    k = np.arange(n)
    if kind == "sine":
        s = amp * np.sin(2 * np.pi * k / draw(st.sampled_from([40, 300, 7])))
    elif kind == "constant":
        s = np.full(n, draw(WILD) * 1e-4)
    elif kind == "walk":
        s = amp * np.cumsum(rng.normal(size=n)) / max(1, np.sqrt(n))
    elif kind == "steps":
        s = amp * np.repeat(rng.uniform(-1, 1, n // 50 + 1), 50)[:n]
    else:
        s = rng.uniform(-amp, amp, n)
    lag = draw(st.sampled_from([0.5, 0.0, 0.9]))
    m = s.copy()
    for i in range(1, n):  # the measurement follows the command with a lag
        m[i] = lag * m[i - 1] + (1 - lag) * s[i]
    m = m + draw(st.sampled_from([1e-4, 0.0, 1e-2])) * rng.normal(size=n)
    for row, value in draw(st.lists(st.tuples(st.integers(0, max(0, n - 1)), st.sampled_from([-np.pi, np.pi, 1e5])),
                                    max_size=4)):
        m[row] = value
    return s, m


@st.composite
def bench_logs(draw, period: float, plausible: bool = False):
    n = draw(st.sampled_from([900, 650, 1300] + ([] if plausible else [200, 5, 1])))
    s, m = draw(signals(n, plausible))
    t = np.arange(n) * period
    if n > 10 and draw(st.booleans()):
        t[n // 2:] += draw(st.sampled_from([0.5 * period, 3 * period, 1.0]))  # a gap (or a jitter)
    header = draw(st.sampled_from(["kp=400", "kp_by_time=0:100;1.5:800", ""]
                                  + ([] if plausible else ["kp=mixed", "kp=abc", "kp=-3", "kp_by_time=junk"])))
    lines = [f"# scarab-log v1 period={period:g} source=fuzz {header}".rstrip(), "t,set_arm,meas_arm"]
    lines += [f"{a!r},{b!r},{c!r}" for a, b, c in zip(t.tolist(), s.tolist(), m.tolist())]
    return "\n".join(lines) + "\n"


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _toml(doc: dict) -> str:
    out = []
    for section, table in doc.items():
        out.append(f"[{section}]")
        out += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(out) + "\n"


POSITIVE = st.floats(min_value=1e-4, max_value=1e3, allow_nan=False)
ANY_NUMBER = st.one_of(POSITIVE, st.floats(min_value=-10, max_value=0, allow_nan=False),
                       st.just(1e308), st.just("x"), st.just(True))


@st.composite
def bench_tomls(draw, wild: bool):
    """The XL-330 description with some numbers redrawn: valid ones (positive, ranges in
    order) or, `wild`, anything."""
    doc = tomllib.loads(PLANT_TOML.read_text())
    value = ANY_NUMBER if wild else POSITIVE
    for section, key in draw(st.lists(st.sampled_from([("load", "mass"), ("load", "length"), ("load", "arm_mass"),
                                                       ("servo", "vin"), ("servo", "kp"), ("servo", "error_gain"),
                                                       ("servo", "max_duty"), ("servo", "resolution"),
                                                       ("plant", "substeps")]), max_size=4)):
        if key == "substeps":
            doc[section][key] = draw(st.integers(-2, 60) if wild else st.integers(1, 4))
        else:
            doc[section][key] = draw(value)
    for key in draw(st.lists(st.sampled_from(["kt", "R", "armature", "coulomb", "viscous"]), max_size=2)):
        if wild:
            doc["calibration"][key] = draw(st.lists(ANY_NUMBER, min_size=0, max_size=4))
        else:
            lo, hi = sorted([draw(POSITIVE), draw(POSITIVE)])
            doc["calibration"][key] = [draw(st.floats(lo, hi)), lo, hi]
    if draw(st.booleans()):
        doc["servo"]["firmware"] = draw(st.sampled_from(["ax12-compliance", "p-duty"] + (["bogus"] if wild else [])))
    return _toml(doc)


def _run_cli(argv) -> tuple[int, str]:
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        rc = scarab_main(argv)
    return rc, err.getvalue()


def _gap_cli(d, log: str, toml: str, with_reference: bool) -> tuple[int, str, dict | None]:
    """`scarab gap` in this process on one log and plant: (exit status, stderr, JSON result);
    asserts the bad-input contract when it fails."""
    (d / "t.csv").write_text(log)
    (d / "p.toml").write_text(toml)
    argv = ["gap", str(d / "t.csv"), "--plant", str(d / "p.toml"), "--json", str(d / "out.json")]
    if with_reference:
        argv += ["--reference", str(d / "t.csv")]
    rc, err = _run_cli(argv)
    event(f"exit {rc}")  # pytest --hypothesis-show-statistics: how many reached a verdict
    assert rc in (0, 2), err
    if rc == 2:
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
        assert not (d / "out.json").exists() and not list(d.glob(".out.json*"))
        return rc, err, None
    result = json.loads((d / "out.json").read_text())
    _finite(result)
    event(f"verdict {result['verdict']['status']}")
    assert result["verdict"]["status"] in ("none", "ambiguous", "named", "named_with_warnings", "unexplained")
    return rc, err, result


@settings(FUZZ, max_examples=15)
@given(log=bench_logs(0.005, plausible=True), toml=bench_tomls(wild=False), with_reference=st.booleans())
def test_the_cli_on_fuzzed_plausible_bench_logs_and_valid_plants_gives_finite_results(tmp_path_factory, log, toml,
                                                                                      with_reference):
    """Logs that move (spikes, gaps and wild commands included) and plants with any valid numbers."""
    _gap_cli(tmp_path_factory.mktemp("fuzz"), log, toml, with_reference)


@settings(FUZZ, max_examples=25)
@given(log=bench_logs(0.005), toml=bench_tomls(wild=True), with_reference=st.booleans())
def test_the_cli_on_any_fuzzed_bench_log_and_plant_gives_a_result_or_one_line(tmp_path_factory, log, toml,
                                                                              with_reference):
    """Anything: tiny and constant logs, angles of 1000 rad, bad headers, invalid TOML values."""
    _gap_cli(tmp_path_factory.mktemp("fuzz"), log, toml, with_reference)


@settings(FUZZ, max_examples=3)
@given(n=st.sampled_from([610, 640, 3]), data=st.data())
def test_the_diagnosis_of_fuzzed_leg_logs_gives_finite_numbers_or_one_line(n, data):
    joints = [data.draw(signals(n, plausible=data.draw(st.booleans()))) for _ in range(3)]
    s = np.column_stack([j[0] for j in joints])
    m = np.column_stack([j[1] for j in joints])
    log = JointLog({"period": "0.01", "source": "fuzz"}, np.arange(n) * 0.01, None, ("coxa", "femur", "tibia"), s, m)
    try:
        result = diagnose(LegPlant(), log).result
    except GapInputError as exc:
        event("input error " + " ".join(str(exc).split()[1:6]))
        assert len(str(exc).splitlines()) == 1 and str(exc)
        return
    event(f"verdict {result['verdict']['status']}")
    json.dumps(result, allow_nan=False)
    _finite(result)


@settings(FUZZ, max_examples=200)
@given(x=st.lists(WILD, min_size=0, max_size=300), resolution=st.sampled_from([0.0, 1e-3, 0.0051]))
def test_the_spike_finder_takes_any_signal(x, resolution):
    x = np.array(x, dtype=float)
    mask = spikes_1d(x, resolution)
    assert mask.shape == x.shape and mask.dtype == bool
    assert mask.sum() <= max(0, len(x)) // 2 + 1  # a spike is rare by construction: far from both neighbours
