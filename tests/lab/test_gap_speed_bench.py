"""The gap speed benchmark reports the median of its repeats and judges it against 60 s."""
import json
import types

import numpy as np
import pytest

from lab.gap import speed


class _Log:
    t = np.array([0.0, 300.0])

    def __len__(self):
        return 2


def _fake(monkeypatch, walls):
    """Each diagnosis takes the next of `walls` seconds on the benchmark's clock."""
    stamps = [0.0]
    for w in walls:
        stamps += [stamps[-1], stamps[-1] + w]
    clock = iter(stamps[1:])
    monkeypatch.setattr(speed.time, "monotonic", lambda: next(clock))
    monkeypatch.setattr(speed, "ensure", lambda spec, root: spec.name)
    monkeypatch.setattr(speed, "read_log", lambda name: _Log())

    def diagnose(*a, **k):
        return types.SimpleNamespace(result={"verdict": {"effects": [{"effect": "spring", "site": "femur"}],
                                                         "shrink": 0.99}})

    import lab.gap.diagnose

    monkeypatch.setattr(lab.gap.diagnose, "diagnose", diagnose)


def test_the_median_of_three_runs_is_judged_not_the_best_or_the_worst(monkeypatch, tmp_path):
    _fake(monkeypatch, [50.0, 70.0, 61.0])
    assert speed.main(["--dir", str(tmp_path), "--json", str(tmp_path / "s.json"), "--repeats", "3"]) == 0
    doc = json.loads((tmp_path / "s.json").read_text())
    assert doc["schema"] == "scarab-gap-speed/2" and doc["repeats"] == 3 and len(doc["runs"]) == 3
    assert doc["wall_s"] == pytest.approx(61.0) and doc["limit_s"] == 60.0 and doc["within_limit"] is False
    assert all(r["verdict"] == ["spring:femur"] for r in doc["runs"])


def test_no_repeats_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        speed.main(["--dir", str(tmp_path), "--json", str(tmp_path / "s.json"), "--repeats", "0"])
    assert exc.value.code == 2 and "--repeats must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()
