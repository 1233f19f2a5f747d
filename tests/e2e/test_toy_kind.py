"""A third kind of run, defined in this module only: a scalar toy plant with messages of its own
runs through ``demo``, ``analyze``, ``report``, ``replay --check`` and ``export`` because it
registers itself (:func:`tubempc.kinds.register`). Nothing outside this module names it: every
process of the run learns it from ``TUBEMPC_KINDS`` (this module's name) and the run itself
from its description file (``--run``).

The toy: ``x+ = a_k x + u`` with ``a_k`` in [0.9, 1.1] (a known schedule), ``|x| <= 5``,
``|u| <= 1``; the design's LMI gain ``u = K x`` drives it from ``x0`` to the origin.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, ClassVar, Literal

import msgspec
import numpy as np
import pytest
from msgspec import Meta

from tubempc import kinds
from tubempc.analysis.scene import FoxgloveOut, json_bytes
from tubempc.artefact import DesignProblem
from tubempc.loop.spec import RunSpec
from tubempc.sets import Polytope
from tubempc.tube_mpc import StepDiagnostics
from tubempc.wire import messages as m

pytestmark = pytest.mark.network

HERE = Path(__file__).resolve().parent
MODULE = Path(__file__).stem

_Int = Annotated[int, Meta(ge=0, le=2**63 - 1)]
_Step = Annotated[int, Meta(ge=0, le=2**31 - 1)]
_X = Annotated[list[Annotated[float, Meta(ge=-1e6, le=1e6)]], Meta(min_length=1, max_length=1)]
_Name = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
_Nonce = Annotated[str, Meta(pattern=r"^[A-Za-z0-9:._-]{0,128}$")]


class ToyState(m.Message, tag="toy.State", kw_only=True):
    """The toy plant's state at step k."""

    SCHEMA: ClassVar[str] = "toy.State"
    robot: _Name
    seq: _Int
    stamp_ns: _Int
    k: _Step
    t: Annotated[float, Meta(ge=0.0, le=1e9)]
    x: _X
    status: Literal["ok", "safe_stop", "done"]
    run: _Nonce
    applied: _Nonce
    ref_k: Annotated[int, Meta(ge=-1, le=2**31 - 1)]

    @property
    def ref_index(self) -> int:
        return self.k if self.ref_k < 0 else self.ref_k


class ToyCommand(m.Message, tag="toy.Command", kw_only=True):
    """The toy controller's input for step k."""

    SCHEMA: ClassVar[str] = "toy.Command"
    robot: _Name
    seq: _Int
    stamp_ns: _Int
    k: _Step
    u: _X
    status: Annotated[str, Meta(pattern=r"^[a-z][a-z0-9_]{0,63}$")]
    step_time_ms: Annotated[float, Meta(ge=0.0, le=3.6e6)]
    design_hash: _Nonce
    run: _Nonce

    @property
    def input(self) -> np.ndarray:
        return self.u


class ToyAnswer:
    def __init__(self, u, step_time_s):
        self.u, self.status, self.step_time_s = u, "ok", step_time_s
        self.diag = StepDiagnostics()  # no QP, no tube


class ToyController:
    """``u = K x`` with the design's first vertex gain, clipped to ``|u| <= 1``."""

    horizon = 1

    def __init__(self, artefact):
        self.K = np.asarray(artefact.gains[0], float)

    def reset(self) -> None:
        pass

    def step(self, x):
        t0 = time.perf_counter()
        u = np.clip(self.K @ np.asarray(x, float), -1.0, 1.0)
        return ToyAnswer(u, time.perf_counter() - t0)


class ToyPlant:
    def __init__(self, x0: float, a: np.ndarray):
        self.x, self.a, self.k, self.u_last = np.array([x0]), a, 0, np.zeros(1)

    def apply(self, u) -> None:
        self.u_last = np.asarray(u, float).reshape(1)
        self.x = self.a[min(self.k, len(self.a) - 1)] * self.x + self.u_last
        self.k += 1


class ToyPlots:
    """The toy's own Foxglove channel (:class:`tubempc.analysis.scene.FoxglovePlots`): its
    state beside its bound, per state."""

    scene = False
    SCHEMA = "toy.foxglove.X"
    JSON_SCHEMA = json.dumps({"type": "object", "required": ["x", "x_max"], "properties": {
        "x": {"type": "number"}, "x_max": {"type": "number"}}}).encode()

    def shared_channels(self):
        return []

    def channels(self, agent):
        return [(f"/foxglove/{agent}/x", self.SCHEMA, self.JSON_SCHEMA)]

    def convert(self, msg, log_ns):
        if not isinstance(msg, ToyState):
            return []
        obj = {"x": float(msg.x[0]), "x_max": 5.0}
        return [FoxgloveOut(f"/foxglove/{msg.robot}/x", self.SCHEMA, json_bytes(obj), log_ns,
                            self.JSON_SCHEMA)]  # fmt: skip


@kinds.register
class ToySpec(RunSpec):
    kind = "toy"
    noun = "toy"
    agent_prefix = "t"
    controllers = ("gain",)
    state_type = ToyState
    command_type = ToyCommand

    def __init__(self, steps: int = 30, x0: float = 2.0):
        self.name, self.Ts, self.horizon = "toy", 0.05, 1
        self.steps, self.x0 = int(steps), float(x0)
        self.a = 1.0 + 0.1 * np.sin(0.3 * np.arange(self.steps + 1))

    @classmethod
    def from_description(cls, doc):
        return cls(steps=doc["steps"], x0=doc["x0"])

    def describe(self):
        return {"kind": "toy", "steps": self.steps, "x0": self.x0}

    def design_problem(self):
        box = Polytope.from_box
        return DesignProblem(
            A_vertices=np.array([[[0.9]], [[1.1]]]), B=np.eye(1), Q=np.eye(1), R=np.eye(1),
            Phi=np.eye(1), Lambda=np.eye(1), X=box([-5.0], [5.0]), W=box([-0.01], [0.01]),
            U=box([-1.0], [1.0]),
        )  # fmt: skip

    def make_controller(self, controller, artefact):
        self.check_controller(controller)
        return ToyController(artefact)

    def observation(self, st, horizon):
        return st.x

    def command(self, robot, seq, stamp_ns, st, answer, design_hash):
        return ToyCommand(robot=robot, seq=seq, stamp_ns=stamp_ns, k=st.k, u=answer.u,
                          status=answer.status, step_time_ms=answer.step_time_s * 1e3,
                          design_hash=design_hash, run=st.run)  # fmt: skip

    def make_plant(self, index=0):
        return ToyPlant(self.x0, self.a)

    def foxglove_plots(self):
        return ToyPlots()

    def state_message(self, plant, robot, seq, stamp_ns, status, run, applied, ref_k):
        return ToyState(robot=robot, seq=seq, stamp_ns=stamp_ns, k=plant.k, t=plant.k * self.Ts,
                        x=plant.x, status=status, run=run, applied=applied,
                        ref_k=ref_k)  # fmt: skip

    @staticmethod
    def held_input(plant):
        return plant.u_last

    @staticmethod
    def safe_input(plant, ref_k):
        return np.zeros(1)

    def recording_metrics(self, run, agent):
        states = run.robots[agent].run_states()
        x = np.array([states[k].x[0] for k in sorted(states)])
        return {"kind": "toy", "steps": int(len(x) - 1), "final_abs_x": float(abs(x[-1])),
                "max_abs_x": float(np.max(np.abs(x))),
                "constraint_violations": {"any": int(np.sum(np.abs(x) > 5.0))},
                "infeasible_steps": 0}  # fmt: skip

    def figures(self, run, design=None):
        import io

        import matplotlib

        matplotlib.use("Agg")
        from matplotlib import pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 2.5))
        for agent, log in sorted(run.robots.items()):
            states = log.run_states()
            ax.plot(sorted(states), [states[k].x[0] for k in sorted(states)], label=agent)
        ax.set_xlabel("step k")
        ax.set_ylabel("x")
        ax.legend()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        plt.close(fig)
        return [("toy_state", "Toy state", "x over the run.", buf.getvalue())]


def _simulate(spec: ToySpec, artefact) -> tuple[np.ndarray, np.ndarray]:
    """The toy run in one process (the oracle of the distributed one)."""
    plant, ctrl = spec.make_plant(), spec.make_controller("gain", artefact)
    xs, us = [plant.x.copy()], []
    for _ in range(spec.steps):
        u = ctrl.step(plant.x).u
        plant.apply(u)
        xs.append(plant.x.copy())
        us.append(u)
    return np.array(xs)[:, 0], np.array(us)[:, 0]


@pytest.fixture(scope="module")
def toy_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("toy")
    desc = out / "toy.json"
    spec = ToySpec(steps=30, x0=2.0)
    desc.write_text(json.dumps(spec.describe()))
    env = dict(os.environ, TUBEMPC_KINDS=MODULE,
               PYTHONPATH=os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(
        [sys.executable, "-m", "services", "demo", "--run", str(desc), "--out", str(out / "run"),
         "--json", "--timeout", "180"],
        capture_output=True, text=True, timeout=400, env=env,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out / "run", json.loads(proc.stdout), env, spec


def _tubempc(env, *args, timeout=180):
    return subprocess.run([sys.executable, "-m", "services", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)  # fmt: skip


@pytest.mark.slow  # a long end-to-end run: the slow tier, which CI runs after the default
def test_the_toy_runs_distributed_as_in_one_process(toy_demo):
    out, result, _env, spec = toy_demo
    assert result["ok"] and result["kind"] == "toy"
    from tubempc.analysis.load import load

    run = load(out / "run.mcap")
    assert run.spec.kind == "toy" and run.spec.steps == spec.steps
    t0 = run.robots["t0"]
    assert t0.states and all(isinstance(s, ToyState) for s in t0.states)
    assert t0.commands and all(isinstance(c, ToyCommand) for c in t0.commands)
    artefact, _ = spec.design()
    x_sim, u_sim = _simulate(spec, artefact)
    states = t0.run_states()
    x_rec = np.array([states[k].x[0] for k in sorted(states)])
    # the same code on the same float64 numbers, msgpack in between: bit for bit
    assert np.array_equal(x_rec, x_sim)
    applied = t0.applied()
    assert np.array_equal([applied[k].u[0] for k in range(spec.steps)], u_sim)
    assert abs(x_sim[-1]) < 0.05 < abs(x_sim[0])  # the gain does drive it home
    met = result["metrics"]
    assert met["kind"] == "toy" and met["steps"] == spec.steps
    assert met["constraint_violations"]["any"] == 0


@pytest.mark.slow  # on the toy's demo (a module fixture, ~6.5 s): the slow tier
def test_analyze_and_report_of_the_toy_ask_its_kind(toy_demo, tmp_path):
    out, result, env, _spec = toy_demo
    proc = _tubempc(env, "analyze", str(out / "run.mcap"), "--json")
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["metrics"] == result["metrics"]
    assert got["run"]["kind"] == "toy" and got["run"]["name"] == "toy"
    html_path = tmp_path / "report.html"
    proc = _tubempc(env, "report", str(out / "run.mcap"), "-o", str(html_path))
    assert proc.returncode == 0, proc.stderr
    page = html_path.read_text()
    assert "Run report — toy &#x27;toy&#x27;" in page or "Run report — toy 'toy'" in page
    assert "Toy state" in page and "data:image/png;base64," in page
    assert (out / "report_toy_state.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # on the toy's demo (a module fixture, ~6.5 s): the slow tier
def test_replay_check_of_the_toy_is_exact(toy_demo):
    out, _result, env, spec = toy_demo
    proc = _tubempc(env, "replay", str(out / "run.mcap"), "--check", "--json")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    got = json.loads(proc.stdout)
    assert got["controller"] == "gain" and got["toy"] == "toy"
    assert got["robots"]["t0"]["steps"] == spec.steps
    assert got["max_abs_diff"] == 0.0 and got["robots"]["t0"]["max_abs_diff_u"] == 0.0


@pytest.mark.slow  # on the toy's demo (a module fixture, ~6.5 s): the slow tier
def test_export_of_the_toy_keeps_its_messages(toy_demo, tmp_path):
    out, _result, env, spec = toy_demo
    dst = tmp_path / "toy.foxglove.mcap"
    proc = _tubempc(env, "export", str(out / "run.mcap"), "--format", "foxglove", "--out",
                    str(dst), "--json")
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["channels"]["tubempc/t0/state"] >= spec.steps
    assert got["channels"]["tubempc/t0/cmd"] == spec.steps
    from mcap.reader import make_reader

    with dst.open("rb") as f:
        schemas = {s.name for s in make_reader(f).get_summary().schemas.values()}
    assert {"toy.State", "toy.Command", ToyPlots.SCHEMA} <= schemas
    # its own plot channel, one message per state (the state's x), by asking the kind
    with dst.open("rb") as f:
        xs = [json.loads(msg.data)["x"] for _s, ch, msg in make_reader(f).iter_messages()
              if ch.topic == "/foxglove/t0/x"]  # fmt: skip
    from tubempc.analysis.load import load

    states = load(out / "run.mcap").robots["t0"].states
    assert xs == [float(st.x[0]) for st in states] and len(xs) >= spec.steps
    assert got["channels"]["/foxglove/t0/x"] == len(xs)


def test_the_toy_messages_refuse_what_their_types_refuse():
    st = ToyState(robot="t0", seq=0, stamp_ns=1, k=0, t=0.0, x=[1.0], status="ok", run="",
                  applied="", ref_k=-1)  # fmt: skip
    assert m.decode(m.encode(st)) == st
    bad = dict(st.to_dict(), x=[float("nan")])
    with pytest.raises(m.MessageError) as info:
        m.decode(msgspec.msgpack.encode(bad))
    assert info.value.field == "x"
    with pytest.raises(m.MessageError, match="missing"):
        m.decode(msgspec.msgpack.encode({k: v for k, v in st.to_dict().items() if k != "run"}))
