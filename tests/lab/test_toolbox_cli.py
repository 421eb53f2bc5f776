"""The `scarab` toolbox as a user runs it: results as JSON, one-line errors with exit 2."""
import json
import subprocess
import sys

SCARAB = [sys.executable, "-m", "lab.cli.toolbox"]


def run(*args):
    return subprocess.run([*SCARAB, *args], capture_output=True, text=True, timeout=300)


def test_walk_writes_its_json(tmp_path):
    out = tmp_path / "walk.json"
    r = run("walk", "--terrain", "flat", "--distance", "0.1", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["schema"] == "scarab-walk/1"
    assert data["reached"] and not data["fell"]
    assert data["distance_m"] >= 0.1 and data["real_time_factor"] > 0


def test_bench_world_runs_and_reports_a_real_time_factor(tmp_path):
    out = tmp_path / "bench.json"
    r = run("bench", "world", "--seconds", "1", "--json", str(out))
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert data["schema"] == "scarab-bench-world/1"
    assert set(data["terrains"]) == {"flat", "rough"} and data["real_time_factor"] > 0


def test_bad_input_gets_one_line_and_exit_2(tmp_path):
    out = tmp_path / "never.json"
    for args in (
        ["walk", "--distance", "-1", "--json", str(out)],
        ["walk", "--effect", "payload:elbow:0.1", "--json", str(out)],
        ["walk", "--estimator", "relu:/nonexistent.model", "--json", str(out)],
        ["walk", "--json", str(tmp_path / "missing-dir" / "x.json"), "--distance", "0.05"],
    ):
        r = run(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists()


def _parsers(parser, path=("scarab",)):
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_option_with_a_default_shows_it_in_help():
    import argparse

    from lab.cli.toolbox import build_parser

    missing = []
    for path, parser in _parsers(build_parser()):
        text = parser.format_help()
        for a in parser._actions:
            if not a.option_strings or a.nargs == 0 or a.default in (None, [], (), argparse.SUPPRESS):
                continue
            shown = parser._get_formatter()._expand_help(a) if a.help else ""
            if "default" not in shown:
                missing.append(f"{' '.join(path)} {a.option_strings[-1]}")
        assert "--help" in text
    assert not missing, missing
