"""The shipped deploy files work: supervisord runs router, learner and 2 actors on loopback with
deploy/supervisord.conf, scales the actors with supervisorctl and restarts a killed one; with
deploy/supervisord-highlevel.conf it runs router, prior service, SAC learner and high-level actors; the
systemd units pass systemd-analyze verify; the Zenoh json5 configs parse (Zenoh rejects unknown keys)."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proc_helpers import stop_group, until as _until

from services.bus.session import Bus, BusConfig
from services.launch.supervisor import StatusMonitor, free_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
BIN = Path(sys.executable).parent


def _ctl(env, *args, conf: Path = DEPLOY / "supervisord.conf") -> str:
    out = subprocess.run([str(BIN / "supervisorctl"), "-c", str(conf), *args], env=env,
                         capture_output=True, text=True, timeout=30)
    return out.stdout.strip()


@pytest.mark.skipif(not (BIN / "supervisord").exists(), reason="supervisor is not installed in this environment")
def test_deploy_supervisord_runs_scales_and_restarts_the_pool(small_store, tmp_path):
    run, endpoint = f"deploy{os.getpid()}", f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "LSP_HOME": str(ROOT), "LSP_PYTHON": sys.executable, "LSP_STATE": str(tmp_path), "LSP_RUN": run,
           "LSP_LISTEN": endpoint, "LSP_CONNECT": endpoint, "LSP_DATA": str(small_store.path), "LSP_ACTORS": "2",
           "LSP_SPARE_ACTORS": "1",
           "LSP_ENVS_PER_ACTOR": "2", "LSP_PRESET": "tiny"}
    sup = subprocess.Popen([str(BIN / "supervisord"), "-c", str(DEPLOY / "supervisord.conf")], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with Bus(BusConfig(connect=[endpoint], run=run, open_timeout_s=60), "status", "deploytest") as bus:
            monitor = StatusMonitor(bus)

            def alive() -> set:
                return {(s["role"], s["id"]) for s in monitor.snapshot()["services"] if s["alive"]}
            base = {("router", "0"), ("learner", "0"), ("actor", "0"), ("actor", "1")}
            assert _until(lambda: base <= alive(), 120), (alive(), _ctl(env, "status"))

            _ctl(env, "start", "lsp-actor-spare:*")                       # scale up: actor id 2
            assert _until(lambda: ("actor", "2") in alive(), 60), _ctl(env, "status")
            _ctl(env, "stop", "lsp-actor-spare:*")                        # and back down
            assert _until(lambda: ("actor", "2") not in alive(), 30)

            pid = int(_ctl(env, "pid", "lsp-actor:lsp-actor_00"))
            os.kill(pid, signal.SIGKILL)
            assert _until(lambda: ("actor", "0") not in alive(), 20)
            assert _until(lambda: _ctl(env, "pid", "lsp-actor:lsp-actor_00") not in ("", "0", str(pid)), 30)
            assert _until(lambda: ("actor", "0") in alive(), 60), "killed actor was not restarted"
        _ctl(env, "shutdown")
        assert sup.wait(60) == 0
    finally:
        stop_group(sup)


@pytest.mark.skipif(not (BIN / "supervisord").exists(), reason="supervisor is not installed in this environment")
def test_deploy_supervisord_runs_highlevel_training(tiny_models, tmp_path):
    """deploy/supervisord-highlevel.conf: router, prior service, SAC learner (its --obs-spec from `lsp highlevel
    spec` in a shell) and 2 Explore actors train together; a spare actor slot joins on demand."""
    conf = DEPLOY / "supervisord-highlevel.conf"
    run, endpoint = f"deployhl{os.getpid()}", f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "LSP_HOME": str(ROOT), "LSP_PYTHON": sys.executable, "LSP_STATE": str(tmp_path), "LSP_RUN": run,
           "LSP_LISTEN": endpoint, "LSP_CONNECT": endpoint, "LSP_VAE_RUN": str(tiny_models[0]),
           "LSP_PRIOR_RUN": str(tiny_models[0]),
           "LSP_HL_TASK": "gototargets", "LSP_HL_PRESET": "tiny", "LSP_METHOD": "explore", "LSP_ACTORS": "2",
           "LSP_SPARE_ACTORS": "1", "LSP_HL_ENVS_PER_ACTOR": "2", "OMP_NUM_THREADS": "1"}
    sup = subprocess.Popen([str(BIN / "supervisord"), "-c", str(conf)], env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        with Bus(BusConfig(connect=[endpoint], run=run, open_timeout_s=60), "status", "deploytest") as bus:
            monitor = StatusMonitor(bus)

            def alive() -> set:
                return {(s["role"], s["id"]) for s in monitor.snapshot()["services"] if s["alive"]}

            def learner(key: str):
                return next((s.get(key, 0) for s in monitor.snapshot()["services"] if s["role"] == "learner"), 0)
            base = {("router", "0"), ("prior", "0"), ("learner", "0"), ("actor", "0"), ("actor", "1")}
            assert _until(lambda: base <= alive(), 120), (alive(), _ctl(env, "status", conf=conf))
            assert _until(lambda: learner("learner/from_actor_0") > 0 and learner("learner/from_actor_1") > 0, 60), \
                (tmp_path / "learner.log").read_text()[-2000:]
            assert _until(lambda: (monitor.snapshot()["prior"] or {}).get("queries", 0) > 0, 60), monitor.snapshot()
            _ctl(env, "start", "lsp-hl-actor-spare:*", conf=conf)          # scale up: actor id 2
            assert _until(lambda: learner("learner/from_actor_2") > 0, 60), _ctl(env, "status", conf=conf)
        _ctl(env, "shutdown", conf=conf)
        assert sup.wait(60) == 0
        assert list((tmp_path / "run" / "checkpoints").glob("learner_*.pt"))
    finally:
        stop_group(sup)


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_deploy_systemd_units_verify(tmp_path):
    units = [DEPLOY / "systemd" / name for name in ("lsp-router.service", "lsp-learner.service", "lsp-prior.service",
                                                     "lsp-sac-learner.service")]
    instances = []
    for template, ident in (("lsp-actor@.service", 7), ("lsp-highlevel-actor@.service", 3)):
        instance = tmp_path / template.replace("@", f"@{ident}")     # verify a concrete instance of the template
        instance.write_text((DEPLOY / "systemd" / template).read_text())
        instances.append(str(instance))
    out = subprocess.run(["systemd-analyze", "verify", *map(str, units), *instances], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert "lsp" not in out.stderr, out.stderr


@pytest.mark.parametrize("name", ["router.json5", "router-tls.json5", "client-tls.json5"])
def test_deploy_zenoh_configs_parse(name):
    zenoh = pytest.importorskip("zenoh")
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
    assert '"multicast"' in config.get_json("scouting") and "false" in config.get_json("scouting/multicast/enabled")


def test_deploy_router_config_serves_clients(tmp_path):
    """``lsp router --zenoh-config deploy/zenoh/router.json5`` accepts a client and routes its samples."""
    zenoh = pytest.importorskip("zenoh")
    from services.bus.router import RouterConfig, make_router_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = RouterConfig(listen=[endpoint], config_file=str(DEPLOY / "zenoh" / "router.json5"))
    router = zenoh.open(make_router_config(cfg)[0])
    try:
        got = []
        with Bus(BusConfig(connect=[endpoint], run="r"), "learner", "0") as a, Bus(BusConfig(connect=[endpoint], run="r"),
                                                                                  "actor", "0") as b:
            a.declare(a.session.declare_subscriber("k", lambda s: got.append(s.payload.to_bytes())))
            time.sleep(0.3)
            b.session.put("k", b"hello")
            assert _until(lambda: got == [b"hello"], 5)
    finally:
        router.close()


def test_deploy_readme_documents_multi_host_use():
    text = (DEPLOY / "README.md").read_text()
    assert "## Running on several machines" in text
    for needle in ("lsp router", "--mode client", "supervisorctl", "lsp-actor@", "router-tls.json5"):
        assert needle in text
    section = text[text.index("## High-level training (SAC) with the prior service"):]
    for needle in ("lsp up --algo sac", "lsp serve prior", "lsp-highlevel-actor@", "supervisord-highlevel.conf",
                   "lsp actors --kind highlevel", "lsp eval highlevel"):
        assert needle in section, needle


def test_router_flags_override_the_config_file_only_when_given(tmp_path):
    """A config file's listen endpoints and limits hold unless a flag is given; a file without endpoints is an
    error (was: a silent plain tcp/127.0.0.1:7447 under a TLS config); the effective TLS state is reported."""
    pytest.importorskip("zenoh")
    from services.bus.router import RouterConfig, describe, make_router_config

    own = tmp_path / "router.json5"
    own.write_text('{ mode: "router", listen: { endpoints: ["tcp/127.0.0.1:17999"] },'
                   ' transport: { unicast: { max_sessions: 77 } } }')
    _, eff = make_router_config(RouterConfig(config_file=str(own)))
    assert eff["listen"] == ["tcp/127.0.0.1:17999"] and eff["transport/unicast/max_sessions"] == 77
    assert eff["transport/unicast/accept_pending"] == 400 and not eff["tls"]
    _, eff = make_router_config(RouterConfig(config_file=str(own), max_sessions=5, listen=["tcp/127.0.0.1:18000"]))
    assert eff["listen"] == ["tcp/127.0.0.1:18000"] and eff["transport/unicast/max_sessions"] == 5
    tls_text = (DEPLOY / "zenoh" / "router-tls.json5").read_text()
    _, eff = make_router_config(RouterConfig(config_file=str(DEPLOY / "zenoh" / "router-tls.json5")))
    assert eff["tls"] and eff["listen"][0].startswith("tls/") and "TLS on" in describe(eff)
    bare = tmp_path / "no-listen.json5"
    bare.write_text(tls_text.replace('listen: { endpoints: ["tls/0.0.0.0:7447"] },', ""))
    with pytest.raises(ValueError, match="names no listen/endpoints"):
        make_router_config(RouterConfig(config_file=str(bare)))
    out = subprocess.run([sys.executable, "-m", "services.cli", "router", "--zenoh-config", str(bare)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "names no listen/endpoints" in out.stderr
