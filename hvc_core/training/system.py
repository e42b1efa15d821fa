"""Actors → replay → learner, with actors pulling parameters from a variable source.

`ActorLearnerSystem.iterate()` gathers finished trajectories from the actor pool, inserts
them into replay, runs the learner for the configured replay ratio and publishes
parameters. The pool is either in-process (serial, for tests and debugging) or Ray actors
(the default: a local Ray sized to the machine, or an existing cluster by address); the
Actor, replay and learner code is the same in both.
"""
from __future__ import annotations

import dataclasses
import os
import re
import time
from typing import Callable

import numpy as np

from hvc_core.rl.replay import TrajectoryReplay
from hvc_core.training.actor import Actor, VariableSource


@dataclasses.dataclass(frozen=True)
class SystemConfig:
    actors: int = 1
    replay_capacity: int = 4000  # trajectories
    min_replay: int = 64  # trajectories before the learner starts
    updates_per_trajectory: float = 0.5
    # While the learner's critic warms up (the actor, fixed, waits for it), its data are all
    # from one policy, so the critic may fit them harder at little cost (critic-only updates).
    warmup_updates_per_trajectory: float = 2.0
    pull_every: int = 10  # trajectories an actor writes between parameter pulls
    publish_every: int = 10  # learner updates between publishing parameters
    trajectories_per_call: int = 4  # trajectories an actor writes per collect call


class _RemoteSource:
    """What a Ray actor holds to pull parameters from the variable-source actor."""

    def __init__(self, handle):
        self.handle = handle

    def get(self, have_version):
        import ray
        return ray.get(self.handle.get.remote(have_version))


class SerialPool:
    def __init__(self, n, make_actor):
        self.source = VariableSource()
        self.actors = [make_actor(i, self.source) for i in range(n)]
        self._next = 0

    def publish(self, version, params):
        self.source.set(version, params)

    def gather(self, per_call):
        a = self.actors[self._next]
        self._next = (self._next + 1) % len(self.actors)
        return [a.collect(per_call)]

    def close(self):
        for a in self.actors:
            a.close()


class RayClusterError(ConnectionError):
    """A Ray cluster that cannot be joined; the message names the cause and the fix."""


_HOST_PORT = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[\w.\-]+):\d+$")
CLUSTER_PROBE_SECONDS = 5.0


def _token_header() -> dict[str, str]:
    """The authorization header ray.init would send from this process: none unless
    RAY_AUTH_MODE=token and a token is found (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH, ~/.ray/auth_token)."""
    from ray._raylet import AuthenticationMode, AuthenticationTokenLoader, get_authentication_mode
    if get_authentication_mode() != AuthenticationMode.TOKEN:
        return {}
    loader = AuthenticationTokenLoader.instance()
    try:
        return dict(loader.get_token_for_http_header()) if loader.has_token() else {}
    except Exception:  # ray.exceptions.AuthenticationError: token mode, but no token anywhere
        return {}


def check_cluster(address: str, timeout: float = CLUSTER_PROBE_SECONDS) -> None:
    """Ask the cluster's GCS for its id, as ray.init does first, with the token ray.init would
    send. ray.init retries an unauthenticated or unanswered call for over a minute and then
    fails without naming the cause; this fails within `timeout` s with the cause and the fix.
    Addresses other than HOST:PORT ('auto', Ray Client's 'ray://…') are left to Ray."""
    if not _HOST_PORT.match(address) or os.environ.get("RAY_USE_TLS", "0") not in ("", "0"):
        return
    import grpc
    from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc
    header = _token_header()
    with grpc.insecure_channel(address) as channel:
        try:
            gcs_service_pb2_grpc.NodeInfoGcsServiceStub(channel).GetClusterId(
                gcs_service_pb2.GetClusterIdRequest(), timeout=timeout, metadata=list(header.items()))
            return
        except grpc.RpcError as e:
            code, details = e.code(), e.details()
    if code == grpc.StatusCode.UNAUTHENTICATED and header:
        raise RayClusterError(f"Ray cluster {address} rejects this shell's token ({details}): set RAY_AUTH_TOKEN "
                              "to the cluster's own, which `ray get-auth-token` prints on its head node")
    if code == grpc.StatusCode.UNAUTHENTICATED:
        raise RayClusterError(f"Ray cluster {address} uses token authentication and this shell sends no token "
                              f"({details}): export RAY_AUTH_MODE=token and RAY_AUTH_TOKEN=<what `ray get-auth-token` "
                              "prints on the head node> (or RAY_AUTH_TOKEN_PATH=<a file holding it>); see the "
                              "README, 'Training on a cluster'")
    raise RayClusterError(f"Ray cluster {address} cannot be reached ({code.name}: {details}; waited up to "
                          f"{timeout:g} s): is `ray start --head --port <port>` running there, and the port open?")


def init_ray(address: str | None = None):
    """Ray, started once per process: a local Ray sized to the machine, or the cluster at
    `address` (checked first by `check_cluster`); returns the module."""
    import ray
    if not ray.is_initialized():
        if address:
            check_cluster(address)
        ray.init(address=address, num_cpus=None if address else os.cpu_count(), include_dashboard=False,
                 log_to_driver=False, ignore_reinit_error=True, configure_logging=False)
    return ray


class RayPool:
    """`n` actors as Ray actors (one CPU each) pulling parameters from one remote variable
    source; each is kept busy with `collect(per_call)` calls. `actor_cls(*make_actor_args(i),
    source=…, **actor_kwargs)` builds actor i (by default the skills' `Actor`)."""

    def __init__(self, n, make_actor_args, actor_kwargs: dict, address: str | None, actor_cls=None):
        self.ray = init_ray(address)
        self.source_handle = self.ray.remote(num_cpus=0)(VariableSource).remote()
        remote_actor = self.ray.remote(num_cpus=1)(actor_cls or Actor)
        self.actors = [remote_actor.remote(*make_actor_args(i), source=_RemoteSource(self.source_handle),
                                           **actor_kwargs) for i in range(n)]
        self.pending: dict = {}

    def publish(self, version, params):
        self.ray.get(self.source_handle.set.remote(version, params))

    def _finished(self, per_call, wait: bool) -> list:
        for a in self.actors:
            if a not in self.pending.values():
                self.pending[a.collect.remote(per_call)] = a
        done, _ = (self.ray.wait(list(self.pending), num_returns=1) if wait else
                   self.ray.wait(list(self.pending), num_returns=len(self.pending), timeout=0))
        out = []
        for ref in done:
            actor = self.pending.pop(ref)
            out.append(self.ray.get(ref))
            self.pending[actor.collect.remote(per_call)] = actor
        return out

    def gather(self, per_call) -> list:
        """The results of at least one actor's call (waits for the first to finish)."""
        return self._finished(per_call, wait=True)

    def poll(self, per_call) -> list:
        """Whatever the actors have finished, without waiting (each is given more work)."""
        return self._finished(per_call, wait=False)

    def close(self):
        for a in self.actors:
            self.ray.kill(a)
        self.ray.kill(self.source_handle)


class ActorLearnerSystem:
    def __init__(self, cfg: SystemConfig, env_fn: Callable, env_args: tuple, policy_fn: Callable, learner,
                 unroll: int, gamma: float, obs_size: int, action_size: int, seed: int = 0,
                 serial: bool = False, ray_address: str | None = None):
        self.cfg, self.learner, self.unroll = cfg, learner, unroll
        spec = {"obs": ((unroll + 1, obs_size), np.float32), "action": ((unroll, action_size), np.float32),
                "reward": ((unroll,), np.float32), "discount": ((unroll,), np.float32),
                "mask": ((unroll,), np.float32), "log_mu": ((unroll,), np.float32)}
        self.replay = TrajectoryReplay(cfg.replay_capacity, spec, seed)
        actor_args = lambda i: (env_fn, env_args, policy_fn, unroll, seed * 1000 + i + 1)  # noqa: E731
        if serial:
            self.pool = SerialPool(cfg.actors, lambda i, src: Actor(*actor_args(i), source=src,
                                                                    pull_every=cfg.pull_every, gamma=gamma))
        else:
            self.pool = RayPool(cfg.actors, actor_args, {"pull_every": cfg.pull_every, "gamma": gamma}, ray_address)
        self.mode = "serial" if serial else "ray"
        self.env_steps = 0
        self.updates_owed = 0.0
        self.actor_seconds = 0.0
        self.learner_seconds = 0.0
        self.publish()

    def publish(self) -> None:
        params = {k: v.detach().clone() for k, v in self.learner.policy.state_dict().items()}
        self.pool.publish(self.learner.steps, params)

    @property
    def learner_transitions(self) -> int:
        """Transitions processed by the learner: updates × batch × unroll (the x-axis)."""
        return self.learner.steps * self.learner.cfg.batch_size * self.unroll

    def iterate(self) -> dict:
        """One gather → insert → learn → publish round; returns what happened."""
        results = self.pool.gather(self.cfg.trajectories_per_call)
        episodes, steps, secs, pulls = [], 0, 0.0, 0
        for r in results:
            self.replay.add_many(r["trajectories"])
            episodes += r["episodes"]
            steps += r["env_steps"]
            secs += r["seconds"]
            pulls = max(pulls, r["pulls"])
            rate = (self.cfg.warmup_updates_per_trajectory if self.learner.warming_up
                    else self.cfg.updates_per_trajectory)
            self.updates_owed += rate * len(r["trajectories"])
        self.env_steps += steps
        self.actor_seconds += secs
        losses = []
        t0 = time.perf_counter()
        if self.replay.size >= self.cfg.min_replay:
            while self.updates_owed >= 1.0:
                losses.append(self.learner.update(self.replay.sample(self.learner.cfg.batch_size)))
                self.updates_owed -= 1.0
                if self.learner.steps % self.cfg.publish_every == 0:
                    self.publish()
        else:
            self.updates_owed = 0.0
        self.learner_seconds += time.perf_counter() - t0
        return {"episodes": episodes, "env_steps": steps, "actor_seconds": secs, "losses": losses,
                "actor_pulls": pulls}

    def close(self) -> None:
        self.pool.close()
