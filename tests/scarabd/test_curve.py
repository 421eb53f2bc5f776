"""CURVE security: `scarabctl keygen`, key validation, and a CURVE-protected daemon that serves a
client holding an authorized key and refuses one without it."""
from __future__ import annotations

import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq
import zmq.auth

from scarabd.security import (KeyFileError, generate_keypair, load_authorized_clients, load_public_key,
                              load_secret_key, make_curve_client, read_certificate)

VENV_BIN = Path(sys.executable).parent


def scarabctl(*args, **kw):
    return subprocess.run([str(VENV_BIN / "scarabctl"), *args], capture_output=True, text=True, timeout=60, **kw)


def run_in_process(main, capsys, *args) -> subprocess.CompletedProcess:
    """A CLI's main() called here (no interpreter start-up, which costs seconds on a busy machine)."""
    code = main(list(args))
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out.out, out.err)


def scarabd(capsys, *args):
    from scarabd.daemon_main import main

    return run_in_process(main, capsys, *args)


def scarabctl_here(capsys, *args):
    from scarabd.ctl import main

    return run_in_process(main, capsys, *args)


@pytest.fixture
def keys(tmp_path):
    """server + one authorized client + a stranger, and a config file that turns CURVE on."""
    kdir, clients = tmp_path / "keys", tmp_path / "keys" / "clients"
    clients.mkdir(parents=True)
    generate_keypair(kdir, "server")
    pub, _ = generate_keypair(kdir, "laptop")
    (clients / "laptop.key").write_bytes(pub.read_bytes())
    generate_keypair(kdir, "stranger")
    cfg = tmp_path / "curve.toml"
    cfg.write_text('[security]\nserver_secret_key = "keys/server.key_secret"\nauthorized_clients = "keys/clients"\n')
    return kdir, cfg


def test_keygen_writes_a_zeromq_certificate_pair_with_a_private_secret(tmp_path, capsys):
    r = scarabctl("keygen", str(tmp_path), "--name", "laptop")  # once through the real executable
    assert r.returncode == 0, r.stderr
    public, secret = tmp_path / "laptop.key", tmp_path / "laptop.key_secret"
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert stat.S_IMODE(public.stat().st_mode) == 0o644
    pair = load_secret_key(secret)
    assert load_public_key(public) == pair.public and zmq.curve_public(pair.secret) == pair.public
    assert b"secret-key" not in public.read_bytes()
    # pyzmq's own reader agrees on the format.
    assert zmq.auth.load_certificate(str(secret)) == (pair.public, pair.secret)
    again = scarabctl_here(capsys, "keygen", str(tmp_path), "--name", "laptop")
    assert again.returncode == 2 and "already exists" in again.stderr and again.stderr.count("\n") == 1
    assert load_secret_key(secret) == pair  # never overwritten
    bad = scarabctl_here(capsys, "keygen", str(public))  # a missing folder is made (test_ctl_fixes.py)
    assert bad.returncode == 2 and "not a directory" in bad.stderr
    assert scarabctl_here(capsys, "keygen", str(tmp_path), "--name", "../evil").returncode == 2


def test_bad_keys_are_refused_with_the_file_named(tmp_path):
    public, secret = generate_keypair(tmp_path, "k")
    secret.chmod(0o640)
    with pytest.raises(KeyFileError, match="accessible by other users.*chmod 600"):
        load_secret_key(secret)
    secret.chmod(0o600)
    with pytest.raises(KeyFileError, match="has no secret-key"):
        public.chmod(0o600)
        load_secret_key(public)
    broken = tmp_path / "broken.key"
    broken.write_text('curve\n    public-key = "tooshort"\n')
    with pytest.raises(KeyFileError, match="broken.key: public-key is not a 40-character"):
        read_certificate(broken)
    other = read_certificate(generate_keypair(tmp_path, "other")[1])
    mixed = tmp_path / "mixed.key_secret"
    mixed.write_text(f'curve\n    public-key = "{other.public.decode()}"\n'
                     f'    secret-key = "{load_secret_key(secret).secret.decode()}"\n')
    with pytest.raises(KeyFileError, match="does not belong"):
        read_certificate(mixed)
    (tmp_path / "empty").mkdir()
    with pytest.raises(KeyFileError, match="no client keys"):
        load_authorized_clients(tmp_path / "empty")


def test_check_config_validates_the_keys_and_refuses_clear_text_remote_binding(keys, capsys):
    kdir, cfg = keys
    ok = scarabd(capsys, "--check-config", "--config", str(cfg), "--hal", "mock")
    assert ok.returncode == 0 and "1 authorized client" in ok.stdout, ok.stderr
    (kdir / "server.key_secret").chmod(0o644)
    bad = scarabd(capsys, "--check-config", "--config", str(cfg), "--hal", "mock")
    assert bad.returncode == 2 and "server.key_secret" in bad.stderr and bad.stderr.count("\n") == 1
    remote = scarabd(capsys, "--check-config", "--hal", "mock", "--command-endpoint", "tcp://0.0.0.0:45999", "--allow-remote")
    assert remote.returncode == 2 and "CURVE is off" in remote.stderr and remote.stderr.count("\n") == 1
    (kdir / "server.key_secret").chmod(0o600)
    curve_remote = scarabd(capsys, "--check-config", "--config", str(cfg), "--hal", "mock",
                           "--command-endpoint", "tcp://0.0.0.0:45999", "--allow-remote")
    assert curve_remote.returncode == 0, curve_remote.stderr


def _wait_curve_ready(d, client, timeout=30.0):
    from scarabd.ctl import DaemonUnavailable

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if d.proc.poll() is not None:
            raise AssertionError(f"scarabd exited with {d.proc.returncode}:\n{d.log()}")
        try:
            return client.call("status")
        except DaemonUnavailable:
            time.sleep(0.05)
    raise AssertionError(f"CURVE daemon not answering an authorized client:\n{d.log()}")


def test_curve_daemon_serves_an_authorized_client_and_refuses_others(start_daemon, keys, capsys):
    from scarabd.ctl import Client, DaemonUnavailable

    kdir, cfg = keys
    d = start_daemon("--config", str(cfg), hal="mock", ready=False)
    server_public = load_public_key(kdir / "server.key")
    laptop = (load_secret_key(kdir / "laptop.key_secret"), server_public)
    stranger = (load_secret_key(kdir / "stranger.key_secret"), server_public)
    good = Client(d.command, timeout=1.0, retries=3, curve=laptop)
    clear = Client(d.command, timeout=0.3, retries=2)
    unknown = Client(d.command, timeout=0.3, retries=2, curve=stranger)
    try:
        status = _wait_curve_ready(d, good)
        assert status["lifecycle"] == "inactive"
        for who in (clear, unknown):
            with pytest.raises(DaemonUnavailable):
                who.call("status")
        assert good.call("stand")["lifecycle"] == "active"  # the authorized client keeps working
    finally:
        for c in (good, clear, unknown):
            c.close()
    assert '"curve_client_rejected"' in d.log()

    # Telemetry is CURVE too: the authorized subscriber hears the daemon, the stranger nothing.
    subs = {}
    for name, curve in (("laptop", laptop), ("stranger", stranger)):
        s = zmq.Context.instance().socket(zmq.SUB)
        s.linger = 0
        make_curve_client(s, *curve)
        s.connect(d.telemetry)
        s.subscribe(b"tick")
        subs[name] = s
    try:
        assert subs["laptop"].poll(10_000), "no telemetry for the authorized subscriber"
        assert not subs["stranger"].poll(1000), "telemetry reached a client with an unknown key"
    finally:
        for s in subs.values():
            s.close()

    common = ["--command-endpoint", d.command, "--telemetry-endpoint", d.telemetry, "--timeout", "0.3", "--retries", "2"]
    keyed = ["--server-key", str(kdir / "server.key"), "--client-key", str(kdir / "laptop.key_secret")]
    r = scarabctl(*common, *keyed, "status")
    assert r.returncode == 0 and "lifecycle active" in r.stdout, r.stderr
    r = scarabctl(*common, "status")
    assert r.returncode == 1 and "no reply" in r.stderr and "--server-key/--client-key" in r.stderr  # the hint
    r = scarabctl_here(capsys, *common, "--server-key", str(kdir / "server.key"), "status")
    assert r.returncode == 2 and "--client-key" in r.stderr

    # The recorder is a client too: with the keys it records, without them it hears nothing.
    from lab.mcap_export import read_recording
    from scarabd.recorder import main as recorder

    tmp = kdir.parent
    r = run_in_process(recorder, capsys, "--telemetry", d.telemetry, "--mcap", str(tmp / "keyed.mcap"),
                       "--duration", "1", *keyed)
    assert r.returncode == 0, r.stderr
    assert len(read_recording(tmp / "keyed.mcap").ticks) > 10
    r = scarabctl(*common, "record", "--mcap", str(tmp / "after.mcap"), "--duration", "1", *keyed)  # keys last
    assert r.returncode == 0, r.stderr
    assert len(read_recording(tmp / "after.mcap").ticks) > 10
    r = run_in_process(recorder, capsys, "--telemetry", d.telemetry, "--mcap", str(tmp / "clear.mcap"),
                       "--duration", "1", "--wait", "1")
    assert r.returncode == 1 and "no telemetry" in r.stderr and not (tmp / "clear.mcap").exists()

    # A second daemon on the same ipc paths finds the first through CURVE instead of stealing them.
    second = subprocess.run([str(VENV_BIN / "scarabd"), "--config", str(cfg), "--hal", "mock", "--log-format", "json",
                             "--command-endpoint", d.command, "--telemetry-endpoint", d.telemetry],
                            capture_output=True, text=True, timeout=60)
    assert second.returncode == 1 and "already running" in second.stderr
    assert d.proc.poll() is None
