"""Securing armd with zenoh's own features: the recipes of docs/security.md, tested.

Each test loads the very example files of ``docs/zenoh/`` (the daemon's and the
clients'), copied to a temporary directory with their site-specific parts
replaced: ``0.0.0.0`` and ``arm-host`` by 127.0.0.1, ``7447`` by a free port and
``/etc/armd`` by the temporary directory (where the dictionary and the
certificates are made).  The daemon runs as ``armd --zenoh-config FILE`` only:
its endpoints come from the file, as in production.

A refused client must fail fast, so the clients that should be turned away use
a short ``Arm`` timeout; whether the arm moved is always checked from an
authorised client.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from armd.client import Arm
from armd.errors import ArmdTimeout, NotConnected
from tests.conftest import REPO, armd_command, free_port

DOCS = REPO / "docs" / "zenoh"
#: The dictionary: the passwords of client-usrpwd.json5 and client-viewer.json5, and a
#: user that daemon-acl.json5 names in no subject.
USERS = {"operator": "change-me-operator", "viewer": "change-me-viewer",
         "stranger": "change-me-stranger"}
START_TIMEOUT = 40.0  # a daemon's start on a busy 2-core VM (imports, model, zenoh)
REFUSED_TIMEOUT = 1.5  # how long a refused client waits for the daemon


def render(name: str, tmp: Path, port: int, replace: dict[str, str] | None = None) -> Path:
    """Copy ``docs/zenoh/<name>`` into ``tmp`` with the site-specific parts replaced.

    ``replace`` (applied first, each must be found) changes the file for a test case.
    """
    text = (DOCS / name).read_text()
    for old, new in (replace or {}).items():
        assert old in text, f"{old!r} is not in {name}"
        text = text.replace(old, new)
    for old, new in {"0.0.0.0": "127.0.0.1", "arm-host": "127.0.0.1", ":7447": f":{port}",
                     "/etc/armd": str(tmp)}.items():
        text = text.replace(old, new)
    path = tmp / name
    path.write_text(text)
    return path


def write_users(tmp: Path) -> None:
    """The usrpwd dictionary the daemon configs point at."""
    users = tmp / "zenoh-users.txt"
    users.write_text("".join(f"{user}:{password}\n" for user, password in USERS.items()))
    users.chmod(0o600)


def connect(config: Path, timeout: float = 5.0) -> Arm:
    """A client configured by ``config`` alone (no endpoint given to ``Arm``)."""
    return Arm("desk6", zenoh_config=config, timeout=timeout)


class Daemon:
    """``armd --zenoh-config FILE --backend sim`` in a subprocess.

    Each is arm desk6, and armd runs one daemon per arm name on a machine: a
    new one stops the module's previous one (its tests, which come before in
    the file, have run).
    """

    running: Daemon | None = None

    def __init__(self, config: Path, client_config: Path) -> None:
        if Daemon.running is not None:
            Daemon.running.stop()
        Daemon.running = self
        self.process = subprocess.Popen(
            armd_command("--zenoh-config", str(config), "--backend", "sim"), cwd=REPO,
            text=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        deadline = time.monotonic() + START_TIMEOUT
        while True:
            if self.process.poll() is not None:
                raise RuntimeError(f"armd exited early: {self.process.communicate()[1]}")
            try:
                connect(client_config, timeout=1.0).close()
                return
            except NotConnected:
                if time.monotonic() > deadline:
                    self.stop()
                    raise
            time.sleep(0.1)

    def stop(self) -> str:
        """Stop the daemon; its stderr."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.communicate(timeout=15)[1]
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.communicate()[1]


def raw_session(port: int, proto: str = "tcp") -> zenoh.Session:
    """A zenoh session without any credentials, straight to the daemon's port."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", f'["{proto}/127.0.0.1:{port}"]')
    return zenoh.open(config)


def replies(session: zenoh.Session, key: str, message: object = None) -> list[zenoh.Reply]:
    """Every reply (ok or error) to a query; zenoh's own timeout error left out."""
    payload = None if message is None else msgpack.packb(message, use_bin_type=True)
    got = list(session.get(key, payload=payload, timeout=1.0))
    return [r for r in got if r.ok is not None or r.err.payload.to_bytes() != b"Timeout"]


def target(arm: Arm, offset: float) -> list[float]:
    """Home shifted by ``offset`` [rad] on every joint, inside the limits."""
    info = arm.info()
    lower, upper = np.array([j["position"] for j in info["joints"]]).T
    return [float(x) for x in np.clip(np.array(info["home"]) + offset, lower + 0.05, upper - 0.05)]


def assert_at(arm: Arm, q: list[float]) -> None:
    """The arm is at rest at ``q``."""
    state = arm.state()
    assert state.mode not in ("moving", "stopping", "streaming"), state.mode
    np.testing.assert_allclose(state.q, q, atol=0.02)  # the sim tracks within mrad


def refused(config: Path) -> float:
    """Try to connect with ``config``: it must raise NotConnected; how long that took."""
    start = time.monotonic()
    with pytest.raises(NotConnected):
        connect(config, timeout=REFUSED_TIMEOUT).close()
    return time.monotonic() - start


# -- user/password -----------------------------------------------------------------


@pytest.fixture(scope="module")
def usrpwd(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, int, Daemon]]:
    tmp = tmp_path_factory.mktemp("usrpwd")
    port = free_port()
    write_users(tmp)
    client = render("client-usrpwd.json5", tmp, port)
    daemon = Daemon(render("daemon-usrpwd.json5", tmp, port), client)
    yield tmp, port, daemon
    daemon.stop()


def test_usrpwd_operator_drives_the_arm(usrpwd: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = usrpwd
    with connect(render("client-usrpwd.json5", tmp, port)) as arm:
        assert arm.info()["arm"] == "desk6"
        q = target(arm, 0.15)
        assert arm.move_joints(q, timeout=30).wait(timeout=30) == "succeeded"
        assert_at(arm, q)
        arm.home(timeout=30)


@pytest.mark.parametrize("credentials", ["none", "wrong password", "unknown user"])
def test_usrpwd_refuses_a_client_without_valid_credentials(
    usrpwd: tuple[Path, int, Daemon], credentials: str
) -> None:
    tmp, port, _ = usrpwd
    line = 'usrpwd: { user: "operator", password: "change-me-operator" },'
    new = {"none": "", "wrong password": line.replace("change-me-operator", "guess"),
           "unknown user": line.replace('"operator"', '"intruder"')}[credentials]
    config = render("client-usrpwd.json5", tmp, port, {line: new})
    assert refused(config) < REFUSED_TIMEOUT + 5.0  # fails fast, no hang


def test_usrpwd_raw_session_without_credentials_reaches_nothing(
    usrpwd: tuple[Path, int, Daemon],
) -> None:
    tmp, port, _ = usrpwd
    with connect(render("client-usrpwd.json5", tmp, port)) as arm:
        arm.home(timeout=30)
        home = arm.state().q.tolist()
        q = target(arm, -0.15)
        intruder = raw_session(port)
        try:
            time.sleep(0.5)  # the handshake is refused; a link would be up by now
            assert intruder.info.peers_zid() == []
            keys = arm.keys
            assert replies(intruder, keys.info) == []
            goal = {"type": "joint", "q": q, "speed": 1.0, "client": {"id": "x", "priority": 9}}
            assert replies(intruder, keys.goal, goal) == []
            # a motion the operator started is not stopped by the intruder's stops
            handle = arm.move_joints(target(arm, 0.15), speed=0.3, wait=False)
            for _ in range(10):
                intruder.put(keys.stop, b"")
                time.sleep(0.05)
            assert handle.wait(timeout=30) == "succeeded"
            arm.home(timeout=30)
            assert_at(arm, home)  # and the intruder's goal never ran
        finally:
            intruder.close()


# -- access control ----------------------------------------------------------------


@pytest.fixture(scope="module")
def acl(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, int, Daemon]]:
    tmp = tmp_path_factory.mktemp("acl")
    port = free_port()
    write_users(tmp)
    client = render("client-usrpwd.json5", tmp, port)
    daemon = Daemon(render("daemon-acl.json5", tmp, port), client)
    yield tmp, port, daemon
    daemon.stop()


def test_acl_operator_may_do_everything(acl: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = acl
    with connect(render("client-usrpwd.json5", tmp, port)) as arm:
        arm.home(timeout=30)
        q = target(arm, 0.15)
        assert arm.move_joints(q, timeout=30).wait(timeout=30) == "succeeded"
        assert_at(arm, q)
        # its stop is obeyed: a slow motion ends before its target
        handle = arm.move_joints(target(arm, -0.15), speed=0.2, wait=False)
        time.sleep(0.3)
        arm.stop(wait=True)
        assert handle.status != "succeeded"
        arm.home(timeout=30)


def test_acl_viewer_watches_but_cannot_command(acl: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = acl
    with connect(render("client-usrpwd.json5", tmp, port)) as operator, \
            connect(render("client-viewer.json5", tmp, port), timeout=REFUSED_TIMEOUT) as viewer:
        operator.home(timeout=30)
        home = operator.state().q.tolist()
        # it watches: state, events, info, fk
        assert viewer.state().seq > 0
        assert viewer.info()["arm"] == "desk6"
        pose = viewer.fk(home)
        assert len(viewer.ik(pose["p"], pose["quat_xyzw"], seed=home)["q"]) == len(home)
        events: list[dict[str, object]] = []
        viewer.on_event(events.append)
        # its goal finds no queryable: no reply, the arm does not move
        with pytest.raises(ArmdTimeout):
            viewer.move_joints(target(viewer, 0.15), wait=False)
        # its stops do not stop the operator's motion
        handle = operator.move_joints(target(operator, -0.15), speed=0.3, wait=False)
        for _ in range(10):
            viewer.stop()
            time.sleep(0.05)
        assert handle.wait(timeout=30) == "succeeded"
        assert events, "the viewer sees the operator's goal events"
        # its stream does not move the arm
        q = operator.state().q.tolist()
        with viewer.stream(timeout=0.5, stop_on_exit=False) as stream:
            for k in stream.ticks(20.0):
                stream.joints(target(viewer, 0.15))
                if k == 10:
                    break
        time.sleep(0.3)
        assert_at(operator, q)
        operator.home(timeout=30)
        assert_at(operator, home)


def operator_session(tmp: Path, port: int) -> zenoh.Session:
    """A raw session with the operator's credentials, in client mode: the daemon routes
    for client-mode sessions, so whatever it is allowed to declare reaches the others."""
    config = render("client-usrpwd.json5", tmp, port, {'mode: "peer"': 'mode: "client"'})
    return zenoh.open(zenoh.Config.from_file(str(config)))


def test_acl_operator_cannot_impersonate_the_daemon(acl: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = acl
    rogue, honest = operator_session(tmp, port), operator_session(tmp, port)
    try:
        forged = rogue.declare_queryable("armd/desk6/goal", lambda q: q.reply(
            "armd/desk6/goal", msgpack.packb({"id": 1, "status": "accepted"})))
        token = rogue.liveliness().declare_token("armd/desk6/alive")
        seen: list[bytes] = []
        sub = honest.declare_subscriber("armd/desk6/state",
                                        lambda sample: seen.append(sample.payload.to_bytes()))
        time.sleep(1.0)
        for _ in range(20):
            rogue.put("armd/desk6/state", b"forged")
            time.sleep(0.01)
        goal = msgpack.packb({"type": "stop"})
        answers = list(honest.get("armd/desk6/goal", payload=goal, timeout=2.0,
                                  consolidation=zenoh.ConsolidationMode.NONE))
        repliers = {str(r.replier_id.zid) for r in answers if r.replier_id is not None}
        alive = list(honest.liveliness().get("armd/desk6/alive", timeout=1.0))
        time.sleep(0.3)
        assert len(repliers) == 1, repliers  # the daemon's answer only
        assert str(rogue.zid()) not in repliers
        assert b"forged" not in seen and seen  # the daemon's state only
        assert len([r for r in alive if r.ok is not None]) == 1
        for entity in (sub, token, forged):
            entity.undeclare()
    finally:
        rogue.close()
        honest.close()


def test_acl_denies_a_user_it_does_not_name(acl: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = acl
    stranger = render("client-usrpwd.json5", tmp, port, {
        '"operator", password: "change-me-operator"': '"stranger", password: "change-me-stranger"'})
    refused(stranger)  # authenticated, but default_permission deny: not even info


# -- TLS -----------------------------------------------------------------------------

OPENSSL = shutil.which("openssl")


def openssl(*args: str | Path, cwd: Path) -> None:
    assert OPENSSL is not None
    subprocess.run([OPENSSL, *map(str, args)], cwd=cwd, check=True, capture_output=True,
                   timeout=60)


def make_pki(folder: Path, hosts: str = "IP:127.0.0.1") -> Path:
    """A throwaway CA, the daemon's certificate (for ``hosts``) and two clients'.

    The clients' are ``client.pem`` (CN operator) and ``viewer.pem`` (CN viewer).

    The same commands as docs/security.md: EC P-256 keys, PEM files.
    """
    folder.mkdir(parents=True)
    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    openssl("req", "-x509", *ec, "-days", "2", "-subj", "/CN=armd test CA",
            "-keyout", "ca.key", "-out", "ca.pem",
            "-addext", "basicConstraints=critical,CA:TRUE",
            "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=folder)
    extensions = {
        "daemon": ("desk6", f"subjectAltName={hosts}\nextendedKeyUsage=serverAuth\n"),
        "client": ("operator", "extendedKeyUsage=clientAuth\n"),
        "viewer": ("viewer", "extendedKeyUsage=clientAuth\n"),
    }
    for name, (cn, ext) in extensions.items():
        (folder / f"{name}.ext").write_text(ext)
        openssl("req", *ec, "-subj", f"/CN={cn}", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                cwd=folder)
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
                "-CAcreateserial", "-days", "2", "-extfile", f"{name}.ext",
                "-out", f"{name}.pem", cwd=folder)
    for key in folder.glob("*.key"):
        key.chmod(0o600)
    return folder


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``tls/`` (the CA the daemons trust) and ``other/`` (an unrelated CA) in one folder."""
    if OPENSSL is None:
        pytest.skip("the openssl command is not installed: it makes the test certificates")
    tmp = tmp_path_factory.mktemp("pki")
    make_pki(tmp / "tls")
    make_pki(tmp / "other")
    return tmp


@pytest.fixture(scope="module")
def tls(pki: Path) -> Iterator[tuple[Path, int, Daemon]]:
    port = free_port()
    daemon = Daemon(render("daemon-tls.json5", pki, port), render("client-tls.json5", pki, port))
    yield pki, port, daemon
    daemon.stop()


@pytest.fixture(scope="module")
def mtls(pki: Path) -> Iterator[tuple[Path, int, Daemon]]:
    port = free_port()
    daemon = Daemon(render("daemon-mtls.json5", pki, port), render("client-mtls.json5", pki, port))
    yield pki, port, daemon
    daemon.stop()


def test_tls_client_trusting_the_ca_drives_the_arm(tls: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = tls
    with connect(render("client-tls.json5", tmp, port)) as arm:
        arm.home(timeout=30)
        q = target(arm, 0.15)
        assert arm.move_joints(q, timeout=30).wait(timeout=30) == "succeeded"
        assert_at(arm, q)
        arm.home(timeout=30)


@pytest.mark.parametrize("client", ["plain tcp", "another CA"])
def test_tls_refuses_plain_tcp_and_untrusted_daemons(
    tls: tuple[Path, int, Daemon], client: str
) -> None:
    tmp, port, _ = tls
    change = {"plain tcp": {'"tls/arm-host': '"tcp/arm-host'},
              "another CA": {"/etc/armd/tls/ca.pem": "/etc/armd/other/ca.pem"}}[client]
    refused(render("client-tls.json5", tmp, port, change))


def test_tls_raw_tcp_session_reaches_nothing(tls: tuple[Path, int, Daemon]) -> None:
    _, port, _ = tls
    intruder = raw_session(port)
    try:
        time.sleep(0.5)
        assert intruder.info.peers_zid() == []
        assert replies(intruder, "armd/desk6/info") == []
    finally:
        intruder.close()


def test_mtls_client_with_a_certificate_drives_the_arm(mtls: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = mtls
    with connect(render("client-mtls.json5", tmp, port)) as arm:
        arm.home(timeout=30)
        q = target(arm, -0.15)
        assert arm.move_joints(q, timeout=30).wait(timeout=30) == "succeeded"
        assert_at(arm, q)
        arm.home(timeout=30)


@pytest.mark.parametrize("client", ["no certificate", "certificate of another CA"])
def test_mtls_refuses_a_client_without_a_trusted_certificate(
    mtls: tuple[Path, int, Daemon], client: str
) -> None:
    tmp, port, _ = mtls
    if client == "no certificate":
        config = render("client-tls.json5", tmp, port)  # trusts the CA, shows no certificate
    else:
        config = render("client-mtls.json5", tmp, port, {
            "/etc/armd/tls/client.": "/etc/armd/other/client."})
    refused(config)


@pytest.fixture(scope="module")
def mtls_acl(pki: Path) -> Iterator[tuple[Path, int, Daemon]]:
    port = free_port()
    daemon = Daemon(render("daemon-mtls-acl.json5", pki, port),
                    render("client-mtls.json5", pki, port))
    yield pki, port, daemon
    daemon.stop()


@pytest.mark.xfail(strict=False, reason=(
    "zenoh 1.10: ACL subjects by cert_common_names give wrong roles (a viewer opened after an "
    "operator in one process gets operator rights; an operator in a fresh process is denied "
    "goals); the same rules by usrpwd user names work (test_acl_*)"))
def test_mtls_acl_roles_by_certificate_common_name(mtls_acl: tuple[Path, int, Daemon]) -> None:
    tmp, port, _ = mtls_acl
    viewer_config = render("client-mtls.json5", tmp, port, {
        "/etc/armd/tls/client.": "/etc/armd/tls/viewer."})
    with connect(render("client-mtls.json5", tmp, port)) as operator, \
            connect(viewer_config, timeout=REFUSED_TIMEOUT) as viewer:
        operator.home(timeout=30)
        home = operator.state().q.tolist()
        assert viewer.info()["arm"] == "desk6"
        assert viewer.state().seq > 0
        with pytest.raises(ArmdTimeout):
            viewer.move_joints(target(viewer, 0.15), wait=False)
        time.sleep(0.3)
        assert_at(operator, home)
        q = target(operator, 0.15)
        assert operator.move_joints(q, timeout=30).wait(timeout=30) == "succeeded"
        assert_at(viewer, q)
        operator.home(timeout=30)
