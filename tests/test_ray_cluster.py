"""`train-ll --ray-address` against a real Ray cluster on loopback that uses token
authentication (`ray start --head`, as on a cluster): with the token it joins and trains;
without it, or with another token, one clear error line within seconds."""
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from hvc_core.training.system import RayClusterError, check_cluster

REPO = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).parent / "ray"


def _free_ports(n: int) -> list[int]:
    """n ports nothing listens on now (none of Ray's defaults, so no clash with another Ray)."""
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _env(home: Path, **extra: str) -> dict:
    """This environment without any Ray settings, HOME where no token file is, plus `extra`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    return {**env, "HOME": str(home), **extra}


@pytest.fixture(scope="module")
def token_cluster():
    """A one-CPU head on 127.0.0.1 with token auth. It runs as `ray start --block` in its own
    process group and is stopped through that process (SIGTERM, then SIGKILL to the group),
    even when a test fails: `ray stop` would stop every Ray on the machine, others' too."""
    if not RAY.is_file():
        pytest.skip(f"no ray CLI beside {sys.executable}")
    root = Path(tempfile.mkdtemp(prefix="hvcray", dir="/tmp"))  # short: Ray's socket paths are limited
    token = secrets.token_hex(16)
    gcs, client, dash, agent, agent_grpc, rt_env, metrics, node, objects = _free_ports(9)
    address = f"127.0.0.1:{gcs}"
    cmd = [str(RAY), "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port", str(gcs),
           "--ray-client-server-port", str(client), "--dashboard-port", str(dash),
           "--dashboard-agent-listen-port", str(agent), "--dashboard-agent-grpc-port", str(agent_grpc),
           "--runtime-env-agent-port", str(rt_env), "--metrics-export-port", str(metrics),
           "--node-manager-port", str(node), "--object-manager-port", str(objects), "--num-cpus", "1",
           "--include-dashboard", "false", "--disable-usage-stats", "--temp-dir", str(root / "ray")]
    (root / "home").mkdir()
    log = open(root / "head.log", "wb")
    head = subprocess.Popen(cmd, env=_env(root / "home", RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _wait_until_up(head, address, root, token)
        yield {"address": address, "token": token, "home": root / "home", "root": root}
    finally:
        _stop(head)
        log.close()
        shutil.rmtree(root, ignore_errors=True)


def _wait_until_up(head: subprocess.Popen, address: str, root: Path, token: str) -> None:
    probe = (f"from hvc_core.training.system import check_cluster; check_cluster({address!r}, timeout=2)")
    deadline = time.time() + 120
    while time.time() < deadline:
        if head.poll() is not None:
            pytest.fail(f"ray start exited with {head.returncode}: {(root / 'head.log').read_text()[-2000:]}")
        ok = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True,
                            env=_env(root / "home", RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token))
        if ok.returncode == 0:
            return
        time.sleep(1)
    pytest.fail(f"the head never answered at {address}: {(root / 'head.log').read_text()[-2000:]}")


def _stop(head: subprocess.Popen) -> None:
    """SIGTERM drains and stops the node's processes; SIGKILL the group if that hangs."""
    if head.poll() is None:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(timeout=45)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(head.pid, signal.SIGKILL)  # anything of the group still there
    except ProcessLookupError:
        pass
    head.wait()


def _train(cluster, run: Path, env: dict) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "hvc_core", "train-ll", "--clip", "09_04", "--run", str(run),
           "--init-from", "hvc_core/data/skills/run.pt", "--critic-warmup", "0", "--steps", "300",
           "--eval-every", "300", "--ray-address", cluster["address"], "--json"]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("settings, words", [
    ({}, "uses token authentication and this shell sends no token"),
    ({"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": "0" * 32}, "rejects this shell's token"),
])
def test_without_the_clusters_token_one_clear_error_within_seconds(token_cluster, tmp_path, settings, words):
    t0 = time.perf_counter()
    out = _train(token_cluster, tmp_path / "run", _env(token_cluster["home"], **settings))
    seconds = time.perf_counter() - t0
    err = [line for line in out.stderr.strip().splitlines()]
    assert out.returncode == 2 and len(err) == 1, out.stderr[-3000:]
    assert err[0].startswith(f"hvc: error: --ray-address: Ray cluster {token_cluster['address']}")
    assert words in err[0] and "ray get-auth-token" in err[0] and "InvalidAuthToken" in err[0], err[0]
    if not settings:
        assert "RAY_AUTH_MODE=token" in err[0] and "RAY_AUTH_TOKEN" in err[0]
    assert seconds < 30, seconds  # ray.init alone retried for over a minute
    assert not (tmp_path / "run").exists()  # nothing written


def test_with_the_token_train_ll_joins_the_cluster_and_trains(token_cluster, tmp_path):
    logs = token_cluster["root"] / "ray" / "session_latest" / "logs"
    drivers_before = set(logs.glob("python-core-driver-*"))
    out = _train(token_cluster, tmp_path / "run",
                 _env(token_cluster["home"], RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=token_cluster["token"]))
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout)
    assert res["env_steps"] >= 300 and res["fraction_tracked"] > 0
    assert set(logs.glob("python-core-driver-*")) - drivers_before  # its driver ran in this cluster's session
    assert (tmp_path / "run" / "checkpoints").is_dir()


def test_an_address_where_nothing_listens_fails_at_once():
    port, = _free_ports(1)
    t0 = time.perf_counter()
    with pytest.raises(RayClusterError, match=f"127.0.0.1:{port} cannot be reached"):
        check_cluster(f"127.0.0.1:{port}", timeout=3)
    assert time.perf_counter() - t0 < 5
