"""Bad input to ``triseek``: exit code 2 and one line on stderr naming the option, the file or
the key and what is wrong -- never a traceback, and nothing made before the refusal.

The classes: every path option (a file where a folder is wanted, a device, a dangling symbolic
link, a folder that cannot be made), run ids, ``--host ROLE=ADDRESS``, keystores a run cannot use
(a readable key, an expired certificate, another role's, another CA's, a bad run id in the ACL),
values of a trace's diags that are not numbers, and a Ctrl-C during the first imports. Most call
``deploy.cli.main`` in-process; a Ctrl-C and a process started by hand with a bad keystore need
real processes."""

from __future__ import annotations

import contextlib
import copy
import datetime
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy import cli
from tests.conftest import ROOT, promptly, triseek_main

RUN = "bad-input"


def _main(argv: list[str], cwd: Path | None = None) -> tuple[int, list[str]]:
    """``triseek argv`` in-process (in ``cwd``): its exit code and its stderr lines; a traceback fails."""
    err = io.StringIO()
    old = os.getcwd()
    try:
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                code = cli.main(argv)
            except SystemExit as e:
                code = e.code
    finally:
        os.chdir(old)
    return code, err.getvalue().strip().splitlines()


def _refused(argv: list[str], *names: str, cwd: Path | None = None) -> str:
    code, lines = _main(argv, cwd)
    assert code == 2 and len(lines) == 1, (argv, code, lines)
    assert all(n in lines[0] for n in names), (names, lines[0])
    return lines[0]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.fixture
def places(tmp_path):
    """A file, a dangling symbolic link, an empty folder and a readable trace-less folder."""
    (tmp_path / "afile").write_text("x")
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    return tmp_path


def test_every_path_option_refuses_what_cannot_serve_before_anything_is_made(places):
    f, dangling = str(places / "afile"), str(places / "dangling")
    under_file = str(places / "afile" / "sub")
    cases = [
        # a folder to write into
        (["run", "--out", f], "--out", "not a folder"),
        (["run", "--out", "/dev/null"], "--out", "/dev/null"),
        (["run", "--out", dangling], "--out", "symbolic link to nothing"),
        (["run", "--out", under_file], "--out", "is not a folder"),
        (["review", f, "--plots", f], "--plots", "not a folder"),
        # a new or empty folder
        (["keystore", f, "--run", RUN], "dir", "not a folder"),
        (["keystore", "/dev/null", "--run", RUN], "dir"),
        (["keystore", dangling, "--run", RUN], "dir", "symbolic link"),
        # a file to read
        (["review", "/dev/null"], "trace", "not a regular file"),
        (["review", str(places / "empty")], "trace", "a folder"),
        (["review", dangling], "trace", "symbolic link"),
        (["run", "--from-trace", str(places / "empty")], "--from-trace"),
        (["trace", "recover", "/dev/null"], "trace"),
        (["bound", "--check", "/dev/null"], "--check"),
        (["netem", "serve", str(places / "nothing.json")], "spec", "no such file"),
        # a folder to read
        (["run", "--keystore", f], "--keystore", "not a folder"),
        (["run", "--keystore", str(places / "nothing")], "--keystore", "no such folder"),
        # a file to write
        (["ideal", "--plot", "/dev/null/x.png"], "--plot", "/dev/null is not a folder"),
        (["ideal", "--plot", str(places / "empty")], "--plot", "not a regular file"),
        (["bound", "--check", f, "--plot", dangling], "--plot"),
        (["trace", "recover", f, "--out", str(places / "empty")], "--out"),
    ]
    before = _tree(places)
    for argv, *names in cases:
        _refused(argv, *names, cwd=places)
    assert _tree(places) == before  # nothing made, not even runs/


def test_a_working_folder_that_cannot_be_written_is_one_line(tmp_path):
    """The default ``runs/<id>`` and a keystore under a folder this user cannot write. As root
    every mode is writable, so there the folder is /sys (a read-only mount), which only the
    attempt itself finds out."""
    if os.geteuid() == 0:
        where = Path("/sys")
    else:
        where = tmp_path / "ro"
        where.mkdir()
        where.chmod(0o555)
    _refused(["run", "--duration", "1"], "runs", cwd=where)
    _refused(["keystore", "ks", "--run", RUN], "ks", cwd=where)
    assert not (where / "runs").exists() and not (where / "ks").exists()


@pytest.mark.parametrize("run_id", ["a/b", "..", ".", "-x", "", "a b", "x" * 300, "a*b"])
def test_a_run_id_that_is_not_one_path_component_is_refused(tmp_path, run_id):
    _refused(["keystore", str(tmp_path / "ks"), "--run", run_id], "--run")
    _refused(["start", "paper-field1", "--run", run_id], "--run")
    assert not (tmp_path / "ks").exists()


@pytest.mark.parametrize("host", ["0=bad name!", "0=", "=1.2.3.4", "7=1.2.3.4", "0", "0=-x.org", "0=a..b",
                                  "0=" + "a" * 64 + ".org", "0=x\x00y"])
def test_a_host_that_no_certificate_can_name_is_refused(tmp_path, host):
    _refused(["keystore", str(tmp_path / "ks"), "--run", RUN, "--host", host], "--host")
    assert not (tmp_path / "ks").exists()


def test_good_hosts_are_accepted(tmp_path):
    code, lines = _main(["keystore", str(tmp_path / "ks"), "--run", RUN, "--host", "0=10.0.0.2",
                         "--host", "router=robot-1.lab.example", "--host", "field=::1"])
    assert code == 0 and not lines


# -- keystores a run cannot use -------------------------------------------------------------


@pytest.fixture(scope="module")
def keystore(tmp_path_factory):
    from common.io.security import make_keystore

    return make_keystore(tmp_path_factory.mktemp("ks") / "ks", RUN, "peer")


def _damaged(keystore: Path, tmp: Path, how) -> Path:
    bad = tmp / "damaged"
    shutil.copytree(keystore, bad)
    how(bad)
    return bad


def _reissue(ks: Path, role: str, *, days: tuple[float, float] = (-1, 7), name: str | None = None,
             ca_key=None) -> None:
    """``role``'s certificate made again with its own key: valid ``days`` from now, common name
    ``name``, signed by ``ca_key`` (default: a new CA's, not the keystore's)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = serialization.load_pem_private_key((ks / f"{role}.key").read_bytes(), None)
    old = x509.load_pem_x509_certificate((ks / f"{role}.pem").read_bytes())
    ca = x509.load_pem_x509_certificate((ks / "ca.pem").read_bytes())
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name or role)]))
            .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now + datetime.timedelta(days=days[0]))
            .not_valid_after(now + datetime.timedelta(days=days[1]))
            .add_extension(old.extensions.get_extension_for_class(x509.SubjectAlternativeName).value, critical=False)
            .sign(ca_key or ec.generate_private_key(ec.SECP256R1()), hashes.SHA256()))
    (ks / f"{role}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _swap(ks: Path, a: str, b: str) -> None:
    for ext in (".pem", ".key"):
        tmp = ks / f"swap{ext}"
        (ks / f"{a}{ext}").rename(tmp)
        (ks / f"{b}{ext}").rename(ks / f"{a}{ext}")
        tmp.rename(ks / f"{b}{ext}")


def _acl_run(ks: Path, run) -> None:
    doc = json.loads((ks / "acl.json").read_text())
    doc["run"] = run
    (ks / "acl.json").write_text(json.dumps(doc))


KEYSTORE_FAULTS = {
    "a readable key": (lambda ks: os.chmod(ks / "1.key", 0o644), "1.key", "readable by others"),
    "a key missing": (lambda ks: (ks / "field.key").unlink(), "field.key", "missing"),
    "an expired certificate": (lambda ks: _reissue(ks, "recorder", days=(-30, -1)), "recorder.pem", "expired"),
    "a certificate not yet valid": (lambda ks: _reissue(ks, "2", days=(2, 9)), "2.pem", "not valid before"),
    "another CA's certificate": (lambda ks: _reissue(ks, "0"), "0.pem", "not signed"),
    "two roles' files swapped": (lambda ks: _swap(ks, "0", "1"), ".pem", "common name"),
    "a key of another role": (lambda ks: shutil.copy(ks / "2.key", ks / "0.key"), "0.key", "not the key"),
    "a certificate that is not PEM": (lambda ks: (ks / "launcher.pem").write_text("hello"), "launcher.pem", "PEM"),
    "a run id with a slash in the ACL": (lambda ks: _acl_run(ks, "../x"), "acl.json", "run id"),
    "a run id that is a number in the ACL": (lambda ks: _acl_run(ks, 7), "acl.json", "run id"),
    "an ACL that is not JSON": (lambda ks: (ks / "acl.json").write_text("{"), "acl.json", "not a triseek"),
}


@pytest.mark.parametrize("fault", list(KEYSTORE_FAULTS))
def test_a_keystore_a_run_cannot_use_is_named_before_anything_is_made(keystore, tmp_path, fault):
    how, file, words = KEYSTORE_FAULTS[fault]
    bad = _damaged(keystore, tmp_path, how)
    out = tmp_path / "run"
    line = _refused(["run", "--keystore", str(bad), "--out", str(out), "--duration", "1"], file, words, cwd=tmp_path)
    assert "Traceback" not in line and not out.exists() and not (tmp_path / "runs").exists()


def test_a_sound_keystore_passes_its_check_and_a_role_needs_only_its_own_key(keystore, tmp_path):
    from common.io.security import check_keystore

    check_keystore(keystore)
    host = _damaged(keystore, tmp_path, lambda ks: [p.unlink() for p in ks.glob("*.key") if p.stem != "0"])
    check_keystore(host, ("0",))  # another host's roles: their certificates only, checked


def test_a_process_started_by_hand_with_an_expired_certificate_says_so_at_once(keystore, tmp_path):
    """The field service, as on another host: one error naming the certificate, within seconds
    (before, it waited for peers its handshakes could never reach)."""
    bad = _damaged(keystore, tmp_path, lambda ks: _reissue(ks, "field", days=(-30, -1)))
    t0 = time.monotonic()
    scenario = ROOT / "deploy" / "scenarios" / "paper-field1.toml"
    proc = subprocess.run([sys.executable, "-m", "field_service", "--scenario", str(scenario), "--run", RUN,
                           "--keystore", str(bad)], capture_output=True, text=True, timeout=30, cwd=ROOT)
    assert proc.returncode != 0 and time.monotonic() - t0 < 10
    assert "field.pem: expired" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_only_the_keystore_a_launcher_made_skips_its_childrens_certificate_checks(keystore, tmp_path, monkeypatch):
    """A launcher's children are told the keystore it made (their certificates are its own):
    they check its files, not its certificates. Any other keystore is checked whole."""
    import zenoh

    from common.io.security import MADE_ENV, SecurityError, made_env, secure
    from deploy.catalog import load
    from deploy.run.launcher import Launcher

    bad = _damaged(keystore, tmp_path, lambda ks: _reissue(ks, "field", days=(-30, -1)))
    with pytest.raises(SecurityError, match="field.pem: expired"):
        secure(zenoh.Config(), bad, "field")
    monkeypatch.setenv(MADE_ENV, str(keystore.resolve()))  # the word for another keystore
    with pytest.raises(SecurityError, match="field.pem: expired"):
        secure(zenoh.Config(), bad, "field")
    monkeypatch.setenv(*made_env(bad).popitem())
    secure(zenoh.Config(), bad, "field")  # (the damage is one only a certificate check finds)
    (bad / "field.key").unlink()
    with pytest.raises(SecurityError, match="field.key: missing"):
        secure(zenoh.Config(), bad, "field")

    launcher = Launcher(load("paper-field1"), tmp_path / "scenario.toml", tmp_path / "out")
    made = launcher._make_keystore()
    try:
        assert launcher.supervisor.env == made_env(made)
    finally:
        shutil.rmtree(made, ignore_errors=True)

# -- a trace's diags are data -----------------------------------------------------------------


@pytest.fixture(scope="module")
def inproc_trace(tmp_path_factory):
    from agents.inproc import run_inproc
    from common.io.trace import read_trace
    from common.scenario import with_overrides
    from deploy.catalog import load

    scenario = with_overrides(load("paper-field1"), {"run.duration": 10.0})
    path = tmp_path_factory.mktemp("diag") / "trace.mcap"
    run_inproc(scenario, RUN, trace=path)
    return scenario, read_trace(path)


ODD_VALUES = [b"\x01\x02", float("nan"), float("inf"), -float("inf"), 2**70, -2**70, "x" * 10_000, [1.0],
              {"a": 1}, True]


def test_every_diag_value_is_data_a_finding_never_an_error(inproc_trace):
    """Every key of every final diag (and the figures a distributed run's diags add) set to bytes,
    NaN, infinities, huge ints, long text, a list, a map: the verdict is computed, serialises as
    strict JSON, and a host figure that is not a number is a finding."""
    from common.io.judge import judge
    from common.io.jsonout import dumps

    scenario, tr0 = inproc_trace
    extra = ("realtime", "latency_p50_s", "wake_lateness_p99_ms", "cpu_s", "serving_cpu_s", "served", "status",
             "error", "wall_s", "planned_misses", "injected")
    for where in ("diags", "service_diags"):
        for role, d in getattr(tr0, where).items():
            for key in sorted({*d, *extra}):
                for value in ODD_VALUES:
                    tr = copy.copy(tr0)
                    diags = copy.deepcopy(getattr(tr0, where))
                    diags[role] = {**diags[role], key: value}
                    setattr(tr, where, diags)
                    verdict = judge(tr, scenario, ideal=False)
                    json.loads(dumps(verdict.as_dict()))
                    if key in ("latency_p50_s", "cpu_s") and where == "diags" and type(value) is not int:
                        assert verdict.status != "ok" and any(key in f for f in verdict.findings), (role, key, value)


def test_a_summary_is_written_whatever_a_diag_holds(inproc_trace, tmp_path):
    """The launcher's summary from a trace whose diags hold bytes: ``summary.json`` is written."""
    from common.io.judge import judge
    from deploy.run.prepare import write_summary

    scenario, tr0 = inproc_trace
    tr = copy.copy(tr0)
    tr.diags = {r: {**d, "latency_p50_s": b"\x00", "realtime": b"fifo"} for r, d in tr0.diags.items()}
    verdict = judge(tr, scenario, ideal=False)
    assert write_summary(tmp_path / "summary.json", verdict.as_dict())
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "degraded"


# -- Ctrl-C during the first second -------------------------------------------------------------


@pytest.mark.parametrize("where", ["the scenario's parse", "the launcher's making"])
def test_a_ctrl_c_whose_interrupt_python_lost_still_stops_the_run(where, tmp_path, monkeypatch, capsys):
    """A SIGINT whose KeyboardInterrupt was raised inside a call Python makes on its own (seen
    beside CPU hogs: in importlib's module-lock weakref callback, "Exception ignored in ...", and
    the run went on to exit 0) is still a Ctrl-C: the run never begins, one line, exit 130, no
    folder."""
    import deploy.cli.run as run_cmd
    import deploy.run.launcher as launcher_mod

    owner, name = (run_cmd, "as_run_reads_it") if where == "the scenario's parse" else (launcher_mod, "Launcher")
    real = getattr(owner, name)

    def lost(*args, **kwargs):
        cli.SIGNALLED.append(signal.SIGINT)  # as interrupt() notes it; its exception went nowhere
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, lost)
    code, _out, err = triseek_main(capsys, "run", "--duration", "1", "--out", str(tmp_path / "run"))
    assert code == 130 and err.strip() == "triseek: interrupted" and not (tmp_path / "run").exists(), (code, err)


def test_an_interrupt_raised_in_a_weakref_callback_is_lost_and_still_seen():
    """The mechanism, in a process of its own: a KeyboardInterrupt raised in a weakref callback
    goes nowhere (CPython prints "Exception ignored in"), and :func:`deploy.cli.raise_if_interrupted`
    raises it at the next place the run moves on."""
    code = ("import gc, os, signal, weakref\n"
            "from deploy import cli\n"
            "signal.signal(signal.SIGINT, cli.interrupt)\n"
            "class T: pass\n"
            "t = T()\n"
            "def cb(_ref):\n"
            "    os.kill(os.getpid(), signal.SIGINT)\n"
            "    for _ in range(1000): pass  # the handler runs here, inside the callback\n"
            "r = weakref.ref(t, cb)\n"
            "del t; gc.collect()\n"
            "print('went on', cli.SIGNALLED, flush=True)\n"
            "try:\n"
            "    cli.raise_if_interrupted()\n"
            "except KeyboardInterrupt:\n"
            "    print('raised', flush=True)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "Exception ignored" in out.stderr, out
    assert out.stdout.splitlines() == [f"went on [{int(signal.SIGINT)}]", "raised"], out


def test_ctrl_c_during_the_first_imports_is_one_line_and_130(tmp_path):
    """SIGINT at several instants of ``triseek run``'s first second (imports, the scenario, the
    folder): exit 130, no traceback; before the run began, one line and no run folder. The
    instants count from when ``deploy.cli`` is imported (``-X importtime`` says so; ``main``, which
    handles the signal, is called next), not from the process's start: in Python's own start-up
    no triseek code runs yet (docs/robustness.md), and on a loaded host that start-up alone can
    take most of a second."""
    import threading

    for n, delay in enumerate((0.1, 0.3, 0.6, 0.9)):
        out = tmp_path / f"run{n}"
        # a run of ~10 wall s: its processes step on SCHED_FIFO, this test does not, and beside
        # CPU hogs a 2 s run (20 steps) was over before the test's SIGINT came (exit 0)
        p = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "deploy.cli", "run", "--duration", "1000",
                              "--out", str(out)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lines: list[str] = []
        ours = threading.Event()

        def read(stream=p.stderr, lines=lines, ours=ours):
            with promptly():
                for line in stream:
                    lines.append(line)
                    if line.startswith("import time:") and line.rstrip().endswith("| deploy.cli"):
                        ours.set()

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        try:
            with promptly():  # the SIGINT at its instant, however loaded the host
                assert ours.wait(60), "".join(lines)[-2000:]
                time.sleep(delay)
                p.send_signal(signal.SIGINT)
            p.wait(60)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait(10)
            reader.join(10)
        stderr = "".join(line for line in lines if not line.startswith("import time:"))
        # 130, or death by SIGINT itself (which a shell also shows as 130)
        assert p.returncode in (130, -signal.SIGINT) and "Traceback" not in stderr, (delay, stderr[-2000:])
        if not (out / "summary.json").exists():  # stopped before the run began
            assert stderr.strip() == "triseek: interrupted" and not out.exists(), (delay, stderr, _tree(tmp_path))


def test_ctrl_c_while_the_run_folder_is_made_leaves_no_folder(tmp_path, monkeypatch, capsys):
    """A Ctrl-C inside ``prepare``, between making the run's folder and writing its scenario (seen
    once in a suite run: an empty folder left, no summary), is one line, 130 and no folder."""
    import signal as signal_module

    from deploy.run import launcher, prepare

    def interrupted(scenario, out_dir, **_kw):
        out_dir.mkdir(mode=0o700)
        (out_dir / prepare.SCENARIO_FILE).write_text("# half written\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(launcher, "prepare", interrupted)
    handlers = {s: signal_module.getsignal(s) for s in (signal_module.SIGINT, signal_module.SIGTERM)}
    out = tmp_path / "run"
    try:
        code = cli.main(["run", "paper-field1", "--duration", "1", "--out", str(out)])
    finally:
        for s, h in handlers.items():
            signal_module.signal(s, h)
    assert code == 130 and capsys.readouterr().err.strip() == "triseek: interrupted"
    assert not out.exists()


def test_a_sigint_ignored_from_the_start_is_handled_from_mains_first_instant(monkeypatch):
    """A command started with SIGINT ignored (a script's `cmd &`) takes Ctrl-C from ``main`` on,
    not only once ``triseek run`` installs its own handler: a SIGINT in between was lost, and the
    run went on to exit 0 (a suite run in the background, docs/robustness.md)."""
    import signal as signal_module

    seen = []
    monkeypatch.setattr(cli, "_main", lambda argv: seen.append(signal_module.getsignal(signal_module.SIGINT)) or 0)
    old = signal_module.signal(signal_module.SIGINT, signal_module.SIG_IGN)
    try:
        assert cli.main([]) == 0
        assert signal_module.getsignal(signal_module.SIGINT) is signal_module.SIG_IGN  # restored after
    finally:
        signal_module.signal(signal_module.SIGINT, old)
    assert seen == [cli.interrupt]
