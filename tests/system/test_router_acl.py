"""The shipped multi-host router configuration (deploy/zenoh/router-tls.json5) enforces who may say what
(docs/DESIGN.md "Trust"), with a real ``lsp router`` process and throwaway certificates made here with openssl
(a CA and a router certificate whose SAN is the IP it is reached at, as deploy/README.md shows): TLS plus one
login per role; only the learner's weights reach subscribers, an actor's forged weights are refused by the
router, actors' trajectories pass, a monitor cannot publish."""
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from proc_helpers import open_session_retrying, stop_group, until
from services.bus.session import BusConfig
from services.launch.supervisor import free_port

zenoh = pytest.importorskip("zenoh")
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
ROLES = ("lsp-learner", "lsp-actor", "lsp-monitor")


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _make_certs(folder: Path) -> None:
    """A CA and a router certificate for 127.0.0.1 (IP SAN), as deploy/README.md "Certificates" does."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out", "ca.pem", "-days", "1",
             "-subj", "/CN=lsp test CA", cwd=folder)
    (folder / "router.ext").write_text("subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                       "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router-key.pem", "-out", "router.csr",
             "-subj", "/CN=lsp-router", cwd=folder)
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca-key.pem", "-CAcreateserial",
             "-out", "router-cert.pem", "-days", "1", "-extfile", "router.ext", cwd=folder)


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: cannot make the test certificates")
    folder = tmp_path_factory.mktemp("tls")
    _make_certs(folder)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router = (DEPLOY / "zenoh" / "router-tls.json5").read_text().replace("/etc/lsp/tls/", f"{folder}/")
    router = router.replace("/etc/lsp/zenoh-users.txt", str(folder / "users.txt"))
    router = router.replace('"tls/0.0.0.0:7447"', json.dumps(endpoint))
    (folder / "router.json5").write_text(router)
    (folder / "users.txt").write_text("".join(f"{role}:pw-{role}\n" for role in ROLES))
    client = (DEPLOY / "zenoh" / "client-tls.json5").read_text().replace("/etc/lsp/tls/", f"{folder}/")
    for role in ROLES:
        text = client.replace('user: "lsp-actor", password: "change-me"', f'user: "{role}", password: "pw-{role}"')
        (folder / f"{role}.json5").write_text(text)
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--zenoh-config", str(folder / "router.json5")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()
        assert "TLS on" in line and "access_control on" in line and endpoint in line, line
        yield folder, endpoint
    finally:
        stop_group(proc)


def _session(folder: Path, endpoint: str, role: str, namespace: bool = True):
    cfg = BusConfig(connect=[endpoint], run="acl", config_file=str(folder / f"{role}.json5"))
    return open_session_retrying(cfg, namespace)


def test_only_the_learner_identity_may_put_weights(acl_router):
    folder, endpoint = acl_router
    learner, actor, monitor = (_session(folder, endpoint, role) for role in ROLES)
    try:
        got = {"monitor": [], "actor": [], "learner": []}         # what each role's subscriber received
        monitor.declare_subscriber("weights/lowlevel", lambda sample: got["monitor"].append(sample.payload.to_bytes()))
        actor.declare_subscriber("weights/lowlevel", lambda sample: got["actor"].append(sample.payload.to_bytes()))
        learner.declare_subscriber("traj/*", lambda sample: got["learner"].append(sample.payload.to_bytes()))
        time.sleep(1.0)
        actor.put("weights/lowlevel", b"forged by an actor")      # refused by the router's access rules
        monitor.put("traj/9", b"forged by a monitor")
        actor.put("traj/3", b"unroll")
        learner.put("weights/lowlevel", b"from the learner")
        assert until(lambda: got["monitor"] and got["learner"] and b"from the learner" in got["actor"], 10), got
        time.sleep(1.0)                                          # anything forged would have arrived by now
        assert got["monitor"] == [b"from the learner"]           # the actor's put never left the router
        assert got["learner"] == [b"unroll"]                     # the monitor's put neither
    finally:
        for s in (learner, actor, monitor):
            s.close()


def test_a_refused_login_or_handshake_is_reported_as_such(acl_router, caplog):
    """Zenoh says "Unable to connect" for a wrong password, a foreign CA and a router that is not up alike;
    the services tell the first two apart from the last."""
    import logging

    from services.bus.session import Bus, why_no_session

    folder, endpoint = acl_router
    wrong = folder / "wrong-password.json5"
    wrong.write_text((folder / "lsp-actor.json5").read_text().replace('password: "pw-lsp-actor"', 'password: "nope"'))
    with caplog.at_level(logging.WARNING, logger="lsp.bus"), pytest.raises(ConnectionError):
        with Bus(BusConfig(connect=[endpoint], run="acl", config_file=str(wrong), open_timeout_s=2.0), "actor", "5"):
            pass
    assert any("is up but refused this session" in r.getMessage() for r in caplog.records), caplog.text
    caplog.clear()
    nowhere = f"tls/127.0.0.1:{free_port()}"
    with caplog.at_level(logging.WARNING, logger="lsp.bus"), pytest.raises(ConnectionError):
        with Bus(BusConfig(connect=[nowhere], run="acl", config_file=str(wrong), open_timeout_s=1.0), "actor", "5"):
            pass
    assert not any("refused" in r.getMessage() for r in caplog.records), caplog.text
    assert why_no_session([nowhere]).startswith("no router at")


def test_only_a_monitor_identity_may_read_the_router_admin_space(acl_router):
    """The admin space ``@/**`` lists every session and route of the router: services get nothing from it, a
    monitor login does (``lsp status``'s client counts come from the router's own metrics either way)."""
    folder, endpoint = acl_router
    actor, learner, monitor = (_session(folder, endpoint, role, namespace=False)      # "@/**", not "acl/@/**"
                               for role in ("lsp-actor", "lsp-learner", "lsp-monitor"))
    try:
        keys = {name: [str(r.ok.key_expr) for r in s.get("@/**", timeout=3.0)         # (each session's own admin
                       if r.ok is not None and not str(r.ok.key_expr).startswith(f"@/{s.zid()}/")]   # space is local)
                for name, s in (("monitor", monitor), ("actor", actor), ("learner", learner))}
        assert any(key.endswith("/router") for key in keys["monitor"]), keys      # the rule works, the space is on
        assert keys["actor"] == [] and keys["learner"] == [], keys
    finally:
        for s in (actor, learner, monitor):
            s.close()
