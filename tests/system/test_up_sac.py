"""``lsp up --algo sac`` (a distributed learning check) with real processes on loopback: router,
``lsp serve prior``, the SAC learner and high-level actors on the kinematic transfer tasks; ``lsp status`` shows
them, a killed actor is restarted, ``lsp actors --kind highlevel`` adds one; ``lsp eval highlevel`` scores the
learner's checkpoints on fixed seeds, and (slow) the trained policy beats the version-0 policy."""
import dataclasses
import json
import os
import subprocess
import sys

import psutil
import pytest

from services import cli
from services.bus.session import Bus, BusConfig
from services.launch.supervisor import ChildSpec, StatusMonitor, _stop_rank, free_port

from proc_helpers import child as _child, service as _service, stop_group as _stop, until as _until

zenoh = pytest.importorskip("zenoh")
LSP = [sys.executable, "-m", "services.cli"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _up_argv(vae_run, run, endpoint, run_dir, *extra):
    return [*LSP, "up", "--algo", "sac", "--preset", "tiny", "--vae-run-dir", str(vae_run), "--actors", "2",
            "--namespace", run, "--listen", endpoint, "--run-dir", str(run_dir), *extra]


def _eval(run_dir, episodes, *extra) -> dict:
    out = subprocess.run([*LSP, "eval", "highlevel", "--run-dir", str(run_dir), "--episodes", str(episodes), "--json",
                          *extra], capture_output=True, text=True, timeout=300, env=ENV)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_up_sac_refuses_bad_launches_with_named_errors(tiny_models, tmp_path, capsys):
    from services.cli.common import EXIT_CONFIG

    run_dir = tiny_models[0]
    base = ["up", "--algo", "sac", "--run-dir", str(tmp_path / "r"), "--preset", "tiny"]
    cases = [([], "--vae-run-dir DIR"), (["--vae-run-dir", str(tmp_path)], "holds no vae.pt"),
             (["--vae-run-dir", str(run_dir), "--method", "bogus"], "--method 'bogus'"),
             (["--vae-run-dir", str(run_dir), "--method", "explore", "--prior-run-dir", str(tmp_path)], "holds no prior.pt"),
             (["--vae-run-dir", str(run_dir), "--preset", "small"], "--preset 'small' is not one of paper, tiny")]
    for flags, needle in cases:
        assert cli.main(base + flags) == EXIT_CONFIG, flags
        err = capsys.readouterr().err
        assert err.startswith("lsp up: ") and needle in err, (flags, err)
    assert cli.main(["actors", "--kind", "highlevel", "--count", "1"]) == EXIT_CONFIG
    assert "--vae-run-dir" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()                    # nothing was started or written


def test_up_sac_children_serve_the_prior_only_when_needed(tiny_models, tmp_path):
    from services.launch import highlevel as hl
    from services.actors.highlevel import obs_spec

    run_dir = str(tiny_models[0])
    plain = hl.make_children("r", "tcp/127.0.0.1:1", tmp_path, hl.HighLevelLaunch(run_dir, preset="tiny"), 2, [])
    assert [c.name for c in plain] == ["router", "learner", "actor-0", "actor-1"]
    explore = hl.make_children("r", "tcp/127.0.0.1:1", tmp_path, hl.HighLevelLaunch(run_dir, preset="tiny",
                                                                                    method="explore"), 1, [])
    assert [c.name for c in explore] == ["router", "prior", "learner", "actor-0"]
    learner, actor = explore[2].argv, explore[3].argv
    spec = json.loads(learner[learner.index("--obs-spec") + 1])
    assert spec == json.loads(json.dumps(dataclasses.asdict(obs_spec(run_dir, "gototargets"))))
    assert learner[learner.index("--method") + 1] == "explore" and actor[actor.index("--method") + 1] == "explore"
    assert learner[learner.index("--policy") + 1] == "highlevel" and "--algo" in learner
    assert explore[1].argv[explore[1].argv.index("--run-dir") + 1] == run_dir
    order = sorted([ChildSpec(n, []) for n in ("router", "learner", "prior", "actor-1", "actor-0")], key=_stop_rank)
    assert [c.name for c in order][2:] == ["prior", "learner", "router"]      # actors stop first
    served = hl.make_children("r", "tcp/127.0.0.1:1", tmp_path, hl.HighLevelLaunch(run_dir, prior_run=run_dir), 1, [],
                              router=False)
    assert [c.name for c in served] == ["prior", "learner", "actor-0"] and "--method" not in served[1].argv


@pytest.fixture
def sac_up(tiny_models, tmp_path):
    """``lsp up --algo sac --preset tiny --method explore`` (so the prior service is queried), a short warm-up."""
    port, run = free_port(), f"upsac{os.getpid()}"
    endpoint, run_dir = f"tcp/127.0.0.1:{port}", tmp_path / "run"
    argv = _up_argv(tiny_models[0], run, endpoint, run_dir, "--method", "explore", "--envs-per-actor", "2",
                    "--learner-arg=--set=warmup_samples=256", "--learner-arg=--checkpoint-every-s=1")
    proc = subprocess.Popen(argv, stdout=open(tmp_path / "up.log", "w"), stderr=subprocess.STDOUT, start_new_session=True,
                            env=ENV)
    try:
        with Bus(BusConfig(connect=[endpoint], run=run, open_timeout_s=60), "status", "test") as bus:
            yield proc, StatusMonitor(bus), run_dir, (run, endpoint)
    finally:
        _stop(proc)
        for child in psutil.Process().children(recursive=True):   # nothing of this test may outlive it
            child.kill()


def test_up_sac_trains_restarts_and_scales(sac_up, tiny_models, tmp_path):
    proc, monitor, run_dir, (run, endpoint) = sac_up
    learner = lambda: _service(monitor.snapshot(), "learner")  # noqa: E731
    ready = _until(lambda: learner().get("learner/updates", 0) >= 5 and monitor.snapshot()["num_actors_alive"] == 2
                   and monitor.snapshot()["episode_return"] is not None, 120)
    assert ready, (monitor.snapshot(), (run_dir / "logs" / "learner.log").read_text()[-2000:])

    status = monitor.snapshot()                               # what `lsp status --json` prints
    alive = {(s["role"], s["id"]) for s in status["services"] if s["alive"]}
    assert {("router", "0"), ("prior", "0"), ("learner", "0"), ("actor", "0"), ("actor", "1")} <= alive, status
    assert status["env_steps_per_s"] > 0 and status["learner_updates_per_s"] > 0 and status["policy_version"] > 0
    assert "loss/critic" in status["losses"] and status["episode_return"] is not None
    assert _until(lambda: (monitor.snapshot()["prior"] or {}).get("queries", 0) > 0, 30), monitor.snapshot()["prior"]

    victim = _child(proc, r"highlevel actor --id 0 ")
    assert victim is not None
    victim.kill()                                              # kill -9: the supervisor restarts it
    assert _until(lambda: (c := _child(proc, r"highlevel actor --id 0 ")) is not None and c.pid != victim.pid, 30)
    before = _service(monitor.snapshot(), "learner").get("learner/from_actor_0", 0)
    assert _until(lambda: learner().get("learner/from_actor_0", 0) > before + 1000, 90), "restarted actor sent nothing"

    pool = subprocess.Popen([*LSP, "actors", "--kind", "highlevel", "--count", "1", "--start-id", "2", "--vae-run-dir",
                             str(tiny_models[0]), "--preset", "tiny", "--envs-per-actor", "1", "--namespace", run, "--connect",
                             endpoint], stdout=open(tmp_path / "pool.log", "w"), stderr=subprocess.STDOUT,
                            start_new_session=True, env=ENV)
    try:
        assert _until(lambda: learner().get("learner/from_actor_2", 0) > 0, 90), (tmp_path / "pool.log").read_text()[-2000:]
    finally:
        assert _stop(pool) == 0
    assert _stop(proc) == 0, (tmp_path / "up.log").read_text()[-2000:]
    names = sorted(p.name for p in (run_dir / "checkpoints").glob("learner_*.pt"))
    assert names[0] == "learner_000000000.pt" and len(names) >= 2, names

    result = _eval(run_dir, 4, "--out", str(tmp_path / "curve.png"))
    rows = result["checkpoints"]
    assert rows[0]["version"] == 0 and rows[-1]["version"] > 0 and rows[-1]["samples"] > 0
    assert result["task"] == "gototargets" and (tmp_path / "curve.png").stat().st_size > 1000


def _learning_run(tiny_models, tmp_path, task: str, updates: int, timeout_s: float) -> dict:
    """``lsp up --algo sac --preset tiny`` (2 actors x 4 envs) until the learner has made ``updates`` updates
    (a budget in updates, not seconds, so a loaded machine is slower but not worse), then evaluate."""
    run, endpoint, run_dir = f"learn{os.getpid()}", f"tcp/127.0.0.1:{free_port()}", tmp_path / task
    argv = _up_argv(tiny_models[0], run, endpoint, run_dir, "--task", task, "--envs-per-actor", "4",
                    "--learner-arg=--no-checkpoint-replay")
    proc = subprocess.Popen(argv, stdout=open(tmp_path / "up.log", "w"), stderr=subprocess.STDOUT, start_new_session=True,
                            env=ENV)
    try:
        with Bus(BusConfig(connect=[endpoint], run=run, open_timeout_s=60), "status", "learn") as bus:
            monitor = StatusMonitor(bus)
            reached = _until(lambda: (monitor.snapshot()["policy_version"] or 0) >= updates, timeout_s)
        assert reached, (monitor.snapshot(), (run_dir / "logs" / "learner.log").read_text()[-2000:])
        assert _stop(proc) == 0
    finally:
        _stop(proc)
        for child in psutil.Process().children(recursive=True):
            child.kill()
    result = _eval(run_dir, 20)
    assert result["checkpoints"][0]["version"] == 0 and result["final_version"] >= updates, result
    return result


def test_up_sac_learns_gotosphere_short(tiny_models, tmp_path):
    """Distributed learning check (CI size): after 3000 SAC updates of ``lsp up --algo sac --preset tiny`` on the
    dense-reward kinematic GoToSphere, the final checkpoint's deterministic policy beats version 0 on the 20 fixed
    seeds (version 0 scores about -990; measured about -575 at 2700 updates)."""
    result = _learning_run(tiny_models, tmp_path, "gotosphere", 3000, 240)
    assert result["final_return"] > result["baseline_return"] + 100.0, result


@pytest.mark.slow
def test_up_sac_learns_gotosphere(tiny_models, tmp_path):
    """The longer learning check: 8000 updates (about 5 minutes on the 2-core machine): a large improvement."""
    result = _learning_run(tiny_models, tmp_path, "gotosphere", 8000, 900)
    assert result["final_return"] > result["baseline_return"] + 300.0, result
