"""Several machines for real (deploy/README.md "Running on several machines"): five Linux network namespaces
joined by veth links to a bridge in the router's namespace stand in for five hosts, and every service runs as
a real process inside its own "host" (``ip netns exec``) over the shipped TLS + access-control router
configuration (deploy/zenoh/router-tls.json5) with throwaway certificates (an IP SAN for the router's address)
and one login per role made here:

    router  10.231.0.1   lsp router
    learner 10.231.0.2   lsp learner (V-MPO, tiny preset) and lsp serve prior
    actor0  10.231.0.3   lsp actor --id 0 (1 env)
    actor1  10.231.0.4   lsp actor --id 1 (1 env)
    monitor 10.231.0.5   lsp status --watch --json, and a probe: PriorClient query + a traj/* observer

Mid-run the test cuts actor 1's link for CUT_S seconds (its bridge port down) and restores it. It asserts that
the learner keeps receiving from actor 0 during the cut (no second without an unroll), that ``lsp status``
marks actor 1 stale within a few seconds and alive again after, that actor 1 reconnects and publishes again,
that actors report current rates, that the checkpoints stay sound, and that weights put by an actor identity
are refused by the router (no actor loads them) and its reads of the router admin space ``@/**`` get nothing.
The actor links get 20 ms delay and 1% loss where the kernel has netem (a message says so where it does not).
Traffic goes only to the addresses given here; every namespace and process is removed afterwards.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path

import pytest

from lsp_core.runio import load_checked
from proc_helpers import until

pytest.importorskip("zenoh")
ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
PROBE = Path(__file__).resolve().parent / "netns_probe.py"
HOSTS = {"router": 1, "learner": 2, "actor0": 3, "actor1": 4, "monitor": 5}
ROLES = {"learner": "lsp-learner", "actor0": "lsp-actor", "actor1": "lsp-actor", "monitor": "lsp-monitor",
         "prior": "lsp-prior"}
ROUTER_IP, PORT = "10.231.0.1", 7447
ENDPOINT = f"tls/{ROUTER_IP}:{PORT}"
CUT_S = float(os.environ.get("LSP_NETNS_CUT_S", 10.0))
# for measuring (docs/results.md), not for CI: more and longer cuts, Zenoh's default lease, bigger actors and learner
CUTS = int(os.environ.get("LSP_NETNS_CUTS", 1))
ENVS, PRESET = os.environ.get("LSP_NETNS_ENVS", "1"), os.environ.get("LSP_NETNS_PRESET", "tiny")
LEASE_MS = int(os.environ.get("LSP_NETNS_LEASE_MS", 6000))   # this test's configs: a 6 s Zenoh lease (default 10 s)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


class Hosts:
    """The five namespaces and their links; :meth:`close` kills whatever runs in them and deletes them."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.ns = {name: f"lsp{tag}{name[0]}{name[-1] if name[-1].isdigit() else ''}" for name in HOSTS}
        self.netem: str | None = None
        self.procs: list[subprocess.Popen] = []

    def build(self) -> None:
        router = self.ns["router"]
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", router, "link", "add", "br0", "type", "bridge")
        _ip("-n", router, "addr", "add", f"{ROUTER_IP}/24", "dev", "br0")
        _ip("-n", router, "link", "set", "br0", "up")
        for name, host in HOSTS.items():
            if name == "router":
                continue
            _ip("-n", router, "link", "add", f"p-{name}", "type", "veth", "peer", "name", "eth0", "netns", self.ns[name])
            _ip("-n", router, "link", "set", f"p-{name}", "master", "br0", "up")
            _ip("-n", self.ns[name], "addr", "add", f"10.231.0.{host}/24", "dev", "eth0")
            _ip("-n", self.ns[name], "link", "set", "eth0", "up")
        for name in ("actor0", "actor1"):        # 20 ms and 1% loss on the actor links, where the kernel has netem
            out = subprocess.run(["tc", "-n", self.ns[name], "qdisc", "add", "dev", "eth0", "root", "netem", "delay", "20ms",
                                  "loss", "1%"], capture_output=True, text=True, timeout=20)
            if out.returncode != 0:
                self.netem = out.stderr.strip().splitlines()[0] if out.stderr.strip() else "tc failed"
                break

    def spawn(self, host: str, argv: list[str], log: Path, stdout=None) -> subprocess.Popen:
        env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
        out = open(log, "w")
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv], env=env, start_new_session=True,
                                stdout=stdout or out, stderr=out, stdin=subprocess.PIPE if stdout else None,
                                text=True)
        self.procs.append(proc)
        return proc

    def link(self, host: str, up: bool) -> None:
        _ip("-n", self.ns["router"], "link", "set", f"p-{host}", "up" if up else "down")

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        end = time.monotonic() + 10
        for proc in self.procs:
            try:
                proc.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        for ns in self.ns.values():
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:                      # anything still in the namespace
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _configs(folder: Path) -> dict[str, Path]:
    """CA, a router certificate for ROUTER_IP (IP SAN), logins, the router's and one client config per role."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "1",
             "-subj", "/CN=lsp netns test CA", cwd=folder)
    (folder / "router.ext").write_text(f"subjectAltName=IP:{ROUTER_IP}\nbasicConstraints=CA:FALSE\n"
                                       "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router-key.pem", "-out", "router.csr",
             "-subj", "/CN=lsp-router", cwd=folder)
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
             "-out", "router-cert.pem", "-days", "1", "-extfile", "router.ext", cwd=folder)
    logins = sorted(set(ROLES.values()))
    (folder / "users.txt").write_text("".join(f"{login}:pw-{login}\n" for login in logins))
    lease = f"link: {{\n      tx: {{ lease: {LEASE_MS}, keep_alive: 4 }},"
    router = (DEPLOY / "zenoh" / "router-tls.json5").read_text().replace("/etc/lsp/tls/", f"{folder}/")
    router = router.replace("/etc/lsp/zenoh-users.txt", str(folder / "users.txt"))
    router = router.replace('"tls/0.0.0.0:7447"', json.dumps(f"tls/{ROUTER_IP}:{PORT}")).replace("link: {", lease, 1)
    out = {"router": folder / "router.json5"}
    out["router"].write_text(router)
    client = (DEPLOY / "zenoh" / "client-tls.json5").read_text().replace("/etc/lsp/tls/", f"{folder}/")
    client = client.replace("link: {", lease, 1)
    for login in logins:
        path = folder / f"{login}.json5"
        path.write_text(client.replace('user: "lsp-actor", password: "change-me"', f'user: "{login}", password: "pw-{login}"'))
        out[login] = path
    return out


def _untrained_models(folder: Path) -> int:
    """A small VAE and Transformer prior, untrained (seeded), as ``lsp serve prior`` loads them (vae.pt, prior.pt):
    this test is about the network, what the prior answers is tested elsewhere. Returns the latent size."""
    import torch

    from lsp_core.models.prior import TransformerPrior, TransformerPriorConfig, prior_checkpoint
    from lsp_core.models.vae import VAE, VAEConfig, vae_checkpoint
    from lsp_core.runio import save_torch

    torch.manual_seed(0)
    vae = VAE(VAEConfig(channels=16, num_res_blocks=1))
    prior = TransformerPrior(TransformerPriorConfig(latent_dim=vae.latent_dim, embed_dim=32, num_blocks=1, mlp_hidden=32,
                                                    max_len=16))
    save_torch(folder / "vae.pt", vae_checkpoint(vae))
    save_torch(folder / "prior.pt", prior_checkpoint(prior, "transformer"))
    return vae.latent_dim


def _lines(proc: subprocess.Popen, into: list) -> threading.Thread:
    """Read JSON lines from ``proc``'s stdout into ``into`` as (arrival time, object)."""
    def pump() -> None:
        for line in proc.stdout:
            try:
                into.append((time.time(), json.loads(line)))
            except json.JSONDecodeError:
                continue
    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    return thread


def _metrics_rows(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    rows = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _state(snap: dict, role: str, ident: str) -> str | None:
    entry = next((s for s in snap["services"] if s["role"] == role and s["id"] == ident), None)
    return None if entry is None else entry.get("state")


def _poll_status(hosts: Hosts, lsp: list, bus: list, cfg: dict) -> int:
    """One ``lsp status --json`` from the monitor host, as an operator polling during an outage would."""
    return subprocess.run(["ip", "netns", "exec", hosts.ns["monitor"], *lsp, "status", *bus, "--zenoh-config",
                           str(cfg["lsp-monitor"]), "--json", "--wait-s", "1.5"], capture_output=True, text=True,
                          timeout=30, env={**os.environ, "PYTHONPATH": str(ROOT)}).returncode


def _cut(hosts: Hosts, last, seen: list, poll) -> dict:
    """Cut actor 1's link for CUT_S seconds (an operator polls ``lsp status`` meanwhile) and restore it; when
    ``lsp status --watch`` said stale, and when it said alive again with a new unroll of actor 1 seen."""
    time.sleep(3.0)
    version = next((e.get("policy_version") for e in last()["services"] if e["role"] == "learner"), None)
    before = next((e.get("env_steps_per_s") for e in last()["services"] if e["role"] == "actor" and e["id"] == "1"), None)
    cut_at = time.time()
    hosts.link("actor1", up=False)
    stale = until(lambda: _state(last(), "actor", "1") == "stale" and time.time(), CUT_S)
    polls = []
    while time.time() < cut_at + CUT_S - 2.5:
        polls.append((round(time.time() - cut_at, 2), poll()))
    time.sleep(max(0.0, cut_at + CUT_S - time.time()))
    hosts.link("actor1", up=True)
    restored_at = time.time()
    back = until(lambda: _state(last(), "actor", "1") == "alive" and any(
        m["event"] == "traj" and m["key"].endswith("traj/1") and m["t"] > restored_at for _, m in seen) and time.time(), 30)
    actor = next((e for e in last()["services"] if e["role"] == "actor" and e["id"] == "1"), {})
    return {"cut_at": cut_at, "restored_at": restored_at, "stale_at": stale or None, "back_at": back or None,
            "polls": polls, "version_at_cut": version,
            "rates_back": {"before_cut": before, **{k: actor.get(k) for k in ("env_steps_per_s", "env_steps_per_s_lifetime")}}}


def _seq_jump(seen: list, cut_at: float, restored_at: float) -> int | None:
    """Actor 1's first unroll number seen after the restore minus its last one before the cut: 1 when it lost
    nothing (it waited while cut off), more when it kept unrolling into a dead session."""
    seqs = [(m["t"], m["seq"]) for _, m in seen if m["event"] == "traj" and m["key"].endswith("traj/1")]
    before = [q for t, q in seqs if t <= cut_at]
    after = [q for t, q in seqs if t > restored_at]
    return after[0] - before[-1] if before and after else None


def _transitions(snaps: list, since: float) -> list:
    """(seconds after ``since``, state) each time ``lsp status`` changed its mind about actor 1."""
    out, prev = [], None
    for t, snap in snaps:
        state = _state(snap, "actor", "1")
        if state != prev:
            out.append((round(t - since, 2), state))
            prev = state
    return out


@pytest.fixture
def hosts():
    if shutil.which("ip") is None or shutil.which("openssl") is None:
        pytest.skip("needs iproute2 (ip) and openssl")
    probe = _ip("netns", "add", f"lspprobe{uuid.uuid4().hex[:6]}", check=False)
    if probe.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {probe.stderr.strip()[:120]}")
    _ip("netns", "del", probe.args[3], check=False)
    h = Hosts()
    try:
        h.build()
        yield h
    finally:
        h.close()


def test_five_hosts_over_tls_survive_a_cut_actor_link(hosts, small_store, tmp_path):
    t_start = time.monotonic()
    cfg = _configs(tmp_path)
    (tmp_path / "models").mkdir()
    latent_dim = _untrained_models(tmp_path / "models")
    run, run_dir, py = f"mh{uuid.uuid4().hex[:6]}", tmp_path / "run", sys.executable
    lsp = [py, "-m", "services.cli"]
    bus = ["--connect", ENDPOINT, "--namespace", run]
    env = ["--task", "tracking", "--latents", "no", "--data", str(small_store.path)]
    if hosts.netem:
        warnings.warn(f"netem is not available on this kernel ({hosts.netem}): the actor links run without "
                      "20 ms delay and 1% loss", stacklevel=1)
    hosts.spawn("router", [*lsp, "router", "--zenoh-config", str(cfg["router"]), "--namespace", run],
                tmp_path / "router.log")
    learner = hosts.spawn("learner", [*lsp, "learner", *bus, "--zenoh-config", str(cfg["lsp-learner"]), "--run-dir",
                                      str(run_dir), *env, "--algo", "vmpo", "--preset", PRESET, "--checkpoint-every-s", "2"],
                          tmp_path / "learner.log")
    hosts.spawn("learner", [*lsp, "serve", "prior", *bus, "--zenoh-config", str(cfg["lsp-prior"]), "--run-dir",
                            str(tmp_path / "models"), "--workers", "1", "--metrics-every-s", "1"], tmp_path / "prior.log")
    for i in (0, 1):
        hosts.spawn(f"actor{i}", [*lsp, "actor", "--id", str(i), *bus, "--zenoh-config", str(cfg["lsp-actor"]),
                                  "--envs-per-actor", ENVS, *env], tmp_path / f"actor{i}.log")
    snaps, seen = [], []
    status = hosts.spawn("monitor", [*lsp, "status", *bus, "--zenoh-config", str(cfg["lsp-monitor"]), "--watch", "0.5",
                                     "--json", "--timeout", "60"], tmp_path / "status.log", stdout=subprocess.PIPE)
    _lines(status, snaps)
    observer = hosts.spawn("monitor", [py, str(PROBE), "observe", *bus, "--zenoh-config", str(cfg["lsp-monitor"]),
                                       "--latent-dim", str(latent_dim)], tmp_path / "observer.log",
                           stdout=subprocess.PIPE)
    _lines(observer, seen)
    log = lambda name: (tmp_path / f"{name}.log").read_text()  # noqa: E731
    last = lambda: snaps[-1][1] if snaps else {"services": []}  # noqa: E731
    try:
        # both actors publish, the learner trains (wait until every service is up)
        up = until(lambda: all(_state(last(), "actor", i) == "alive" for i in "01")
                   and last().get("learner_updates", 0) >= 2, 150)
        assert up, (last(), log("router")[-600:], log("learner")[-1500:], log("actor1")[-1500:])
        assert "TLS on" in log("router") and "access_control on" in log("router")
        t_ready = time.monotonic()

        # meanwhile on actor 0's host, untouched by the cut: an actor login forges weights and reads @/**
        forger = hosts.spawn("actor0", [py, str(PROBE), "forge", *bus, "--zenoh-config", str(cfg["lsp-actor"])],
                             tmp_path / "forge.log", stdout=subprocess.PIPE)
        cuts = [_cut(hosts, last, seen, lambda: _poll_status(hosts, lsp, bus, cfg)) for _ in range(CUTS)]
        forged = forger.communicate(timeout=60)[0]
        time.sleep(1.0)
        final = last()
        os.killpg(learner.pid, signal.SIGTERM)       # a clean stop writes the final checkpoint
        learner_rc = learner.wait(60)
    finally:
        for proc in (status, observer):
            if proc.poll() is None:
                proc.stdin.close()
        wall = time.monotonic() - t_start

    rows = _metrics_rows(run_dir)
    received = [(r["time"], r.get("learner/received", 0)) for r in rows]
    gap_rows = [(r["time"], r["learner/receive_gap_max_s"]) for r in rows if "learner/receive_gap_max_s" in r]
    timeline = {"startup_s": round(t_ready - t_start, 1), "wall_s": round(wall, 1), "netem": hosts.netem,
                "lease_ms": LEASE_MS, "cuts": []}
    for cut in cuts:
        at, until_t = cut["cut_at"], cut["restored_at"]
        timeline["cuts"].append({
            "stale_after_s": cut["stale_at"] and round(cut["stale_at"] - at, 2),
            "alive_after_restore_s": cut["back_at"] and round(cut["back_at"] - until_t, 2),
            "restored_s": round(until_t - at, 2), "polls": cut["polls"], "rates_back": cut["rates_back"],
            "received": [(round(t - at, 2), n) for t, n in received if at - 5 < t < until_t + 8],
            "actor1_seq_jump": _seq_jump(seen, at, until_t),
            "learner_gap_max_s": [(round(t - at, 2), round(g, 2)) for t, g in gap_rows if at - 5 < t < until_t + 8],
            "observed": [(round(m["t"] - at, 2), m["key"].rsplit("/", 1)[-1]) for _, m in seen
                         if m["event"] == "traj" and at - 3 < m["t"] < until_t + 8],
            "actor1_states": _transitions([(t, s) for t, s in snaps if at - 3 < t < until_t + 10], at)})
    (tmp_path / "timeline.json").write_text(json.dumps(timeline))
    print(json.dumps(timeline))
    for cut, record in zip(cuts, timeline["cuts"]):
        assert cut["stale_at"], f"status never marked the cut actor stale: {record}"
        assert cut["back_at"], f"the cut actor never came back: {record}"
        # the learner kept receiving from actor 0 during the cut: the observer on the fifth host saw no gap > 2.5 s,
        # the learner's own inbox neither (timed in its Zenoh callback), and every metrics row it wrote during the
        # cut counts more unrolls received than the one before
        during = sorted(m["t"] for _, m in seen if m["event"] == "traj" and m["key"].endswith("traj/0")
                        and cut["cut_at"] <= m["t"] <= cut["restored_at"])
        gaps = [b - a for a, b in zip([cut["cut_at"], *during], [*during, cut["restored_at"]])]
        assert during and max(gaps) < 2.5, f"traj/0 gaps during the cut up to {max(gaps):.1f}s: {record}"
        learner_gaps = [g for t, g in gap_rows if cut["cut_at"] + 1 <= t <= cut["restored_at"] + 1]
        assert learner_gaps and max(learner_gaps) < 2.5, f"the learner's inbox went silent: {record}"
        inside = [n for t, n in received if cut["cut_at"] + 1 <= t <= cut["restored_at"]]
        assert len(inside) >= 3 and all(b > a for a, b in zip(inside, inside[1:])), f"learner stalled: {record}"
    # current rates: right after the outage the cut actor's last-10-s rate is well below its rate before the cut
    # (the lifetime average is kept beside it); a later cut starts while the window still holds the one before
    rates = cuts[0]["rates_back"]
    assert rates["env_steps_per_s"] < 0.7 * rates["before_cut"] and rates["env_steps_per_s_lifetime"] > 0, timeline
    # the prior answered the fifth host
    assert any(m["event"] == "prior" and m["finite"] for _, m in seen), seen[:5]
    # forged weights: the router refused them, no actor loads them; the actor reads nothing of the admin space
    events = [json.loads(line) for line in forged.splitlines() if line.startswith("{")]
    assert any(e["event"] == "forged" for e in events), (forged, log("forge")[-1500:])
    assert next(e for e in events if e["event"] == "admin")["keys"] == [], events
    for i in "01":
        actor = next(s for s in final["services"] if s["role"] == "actor" and s["id"] == i)
        assert actor.get("policy_version", -1) < 10**9 and actor.get("weights_refused") == 0, actor
        assert "env_steps_per_s_lifetime" in actor, actor
    # nothing in the checkpoints is lost: every kept one verifies, and the learner checkpointed past the cut
    assert learner_rc == 0, log("learner")[-1500:]
    ckpts = sorted((run_dir / "checkpoints").glob("learner_*.pt"))
    states = [load_checked(p) for p in ckpts]
    assert states and all(state["algo"] == "vmpo" for state in states)
    assert max(state["version"] for state in states) > cuts[-1]["version_at_cut"], [s["version"] for s in states]
