"""The ``tubempc`` command line: help, JSON output, errors that name the field, no tracebacks."""

import json
import os
import subprocess
import sys

import pytest

from services.cli import build_parser, main

SIMULATE_KEYS = {
    "controller",
    "horizon",
    "steps",
    "distance_m",
    "max_abs_error",
    "rms_error",
    "constraint_violations",
    "infeasible_steps",
    "step_time_ms",
}


def run_cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "services", *args], capture_output=True, text=True, timeout=timeout
    )


def test_every_subcommand_has_help(capsys):
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    names = set(sub.choices)
    expected = {
        "simulate",
        "compare",
        "results",
        "bench",
        "demo",
        "router",
        "design",
        "plant",
        "controller",
        "recorder",
    }
    assert expected <= names
    for name in sorted(names):
        with pytest.raises(SystemExit) as e:
            main([name, "--help"])
        assert e.value.code == 0
        assert "usage: tubempc " + name in capsys.readouterr().out


@pytest.mark.parametrize("controller", ["online", "offline", "lf"])
def test_simulate_json_has_the_documented_keys(controller, capsys):
    assert main(["simulate", "--scenario", "smoke", "--controller", controller, "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert SIMULATE_KEYS <= set(m)
    assert m["controller"] == controller and m["steps"] == 19
    assert set(m["max_abs_error"]) == {"longitudinal_m", "lateral_m", "orientation_deg"}
    assert set(m["step_time_ms"]) == {"median", "p99", "max"}
    assert m["constraint_violations"]["any"] == 0


def test_simulate_horizon_and_seed_overrides(capsys):
    assert main(["simulate", "--scenario", "smoke", "--horizon", "7", "--seed", "3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["horizon"] == 7


def test_simulate_out_writes_data_and_figures(tmp_path, capsys):
    assert main(["simulate", "--scenario", "smoke", "--out", str(tmp_path), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    assert (tmp_path / "smoke-online.npz").stat().st_size > 0
    assert json.loads((tmp_path / "metrics.json").read_text())["steps"] == 19
    pngs = list(tmp_path.glob("*.png"))
    assert pngs and all(p.stat().st_size > 5000 for p in pngs)
    assert len(m["figures"]) == len(pngs)


@pytest.mark.slow  # three closed-loop runs and their figures (~5 s): the slow tier
def test_compare_writes_a_table_of_three_controllers(tmp_path):
    out = run_cli("compare", "--scenario", "smoke", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    table = (tmp_path / "metrics.md").read_text()
    for name in ("online", "offline", "lf"):
        assert name in table


@pytest.mark.parametrize(
    "args, message",
    [
        (["simulate", "--scenario", "no-such-scenario"], "unknown scenario"),
        (["simulate", "--scenario", "{path}"], "controller.N"),
    ],
)
def test_bad_scenario_gives_a_clear_error_and_no_traceback(tmp_path, args, message):
    bad = tmp_path / "bad.toml"
    bad.write_text('[controller]\nN = "three"\n')
    args = [a.replace("{path}", str(bad)) for a in args]
    out = run_cli(*args)
    assert out.returncode == 1
    assert message in out.stderr and "Traceback" not in out.stderr


def test_no_command_prints_help():
    out = run_cli()
    assert out.returncode == 2 and "COMMAND" in out.stdout


@pytest.mark.parametrize("value", ["-1", "nan", "inf", "soon"])
def test_controller_refuses_a_bad_gather_time(value, capsys):
    with pytest.raises(SystemExit) as e:
        main(["controller", "--gather-ms", value])
    assert e.value.code == 2
    assert "--gather-ms" in capsys.readouterr().err


def test_controller_parses_the_batching_options():
    args = build_parser().parse_args(
        ["controller", "--min-batch", "0", "--gather-ms", "1.5", "--gather-max-ms", "4"]
    )
    assert (args.min_batch, args.gather_ms, args.gather_max_ms) == (0, 1.5, 4.0)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--role-config", "pilot=x.json5"], "ROLE=FILE with ROLE in launcher"),
        (["--role-config", "plant=/nonexistent/plant.json5"], "no such file"),
        (["--hung-after", "-1"], "not a duration"),
        (["--fault", "controller"], "SERVICE@SECONDS"),
    ],
)
def test_demo_usage_errors_say_what_is_wrong(args, message, capsys):
    with pytest.raises(SystemExit) as e:
        main(["demo", *args])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert args[0] in err and message in err, err


def test_demo_parses_role_configs_and_the_hung_time(tmp_path):
    f = tmp_path / "plant.json5"
    f.write_text("{}")
    from services.launcher import DemoOptions

    args = build_parser().parse_args(["demo", "--role-config", f"plant={f}", "--hung-after", "0"])
    opt = DemoOptions.from_args(args)
    assert opt.role_configs == {"plant": str(f)} and opt.hung_after_s == 0.0


# --------------------------------------------------------------------------- any system
SYSTEM_FILE = """
[system]
name = "double_integrator"
Ts = 0.1
[model]
A0 = [[1.0, 0.1], [0.0, 1.0]]
A = [[[0.0, 0.0], [0.0, -0.05]]]
B = [[0.005], [0.1]]
[parameters]
names = ["friction"]
lower = [0.0]
upper = [1.0]
preview = "hold"
schedule = ["0.5 + 0.5 * sin(0.01 * k)"]
[weights]
Q = [1.0, 1.0]
R = [0.1]
[sets]
X = { lower = [-5.0, -2.0], upper = [5.0, 2.0] }
U = { lower = [-1.0], upper = [1.0] }
W = { lower = [-0.01, -0.01], upper = [0.01, 0.01] }
[controller]
N = 10
[simulation]
steps = 200
x0 = [1.0, 0.0]
"""


def test_simulate_a_system_file_json(tmp_path, capsys):
    path = tmp_path / "di.toml"
    path.write_text(SYSTEM_FILE)
    assert main(["simulate", "--system", str(path), "--json", "--seed", "4"]) == 0
    m = json.loads(capsys.readouterr().out)
    for key in ("controller", "horizon", "steps", "constraint_violations", "infeasible_steps",
                "fallback_steps", "step_time_ms", "max_abs_state", "max_abs_input"):
        assert key in m, key
    assert m["steps"] == 200 and m["seed"] == 4 and m["horizon"] == 10
    assert m["constraint_violations"] == {"state": 0, "input": 0, "any": 0}
    assert m["infeasible_steps"] == 0 and m["fallback_steps"] == 0
    assert len(m["max_abs_state"]) == 2 and m["max_abs_input"][0] <= 1.0 + 1e-9


def test_simulate_a_system_with_runs_steps_horizon_and_figures(tmp_path, capsys):
    path = tmp_path / "di.toml"
    path.write_text(SYSTEM_FILE)
    out = tmp_path / "out"
    argv = ["simulate", "--system", str(path), "--runs", "3", "--steps", "40", "--horizon", "6",
            "--out", str(out), "--json"]
    assert main(argv) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["steps"] == 40 and m["horizon"] == 6 and m["runs"]["count"] == 3
    for name in ("states", "inputs", "parameters", "tube", "sets"):
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "metrics.json").read_text())["runs"]["seeds"] == [0, 2]


@pytest.mark.parametrize(
    "edit, message",
    [
        (("R = [0.1]", "R = [-0.1]"), "weights.R: must be positive definite"),
        # the badly scaled LMI as given, on one solver: only inaccurate, with its margin
        (("[controller]", '[design]\nscaling = "none"\nsolver = "CLARABEL"\n[controller]'),
         "solved only inaccurately"),
        (("[sets]", "[set]"), "set: unknown section"),
        # no common quadratic Lyapunov function: the vertices of B-less switching
        pytest.param(
            ("A0 = [[1.0, 0.1], [0.0, 1.0]]\nA = [[[0.0, 0.0], [0.0, -0.05]]]\n"
             "B = [[0.005], [0.1]]",
             "vertices = [[[0.0, 2.0], [0.0, 0.0]], [[0.0, 0.0], [2.0, 0.0]]]\nB = [[0.0], [0.0]]"),
            "infeasible", marks=pytest.mark.slow),
    ],
)
def test_bad_or_infeasible_system_gets_one_clear_message(tmp_path, edit, message):
    base = SYSTEM_FILE
    if "scaling" in edit[1]:  # the shipped badly scaled system
        from importlib import resources

        base = (resources.files("tubempc") / "systems" / "lpv2.toml").read_text()
    assert edit[0] in base
    text = base.replace(*edit)
    if "vertices" in edit[1]:
        text = text.replace('names = ["friction"]\nlower = [0.0]\nupper = [1.0]\n',
                            'names = ["a", "b"]\n')
        text = text.replace('schedule = ["0.5 + 0.5 * sin(0.01 * k)"]',
                            'schedule = ["0.5", "0.5"]')
    path = tmp_path / "bad.toml"
    path.write_text(text)
    env = {**os.environ, "TUBEMPC_CACHE": str(tmp_path / "cache")}  # a design of its own
    out = subprocess.run([sys.executable, "-m", "services", "simulate", "--system", str(path)],
                         capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 1
    assert message in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_system_options_are_checked(capsys):
    assert main(["simulate", "--controller", "nominal"]) == 1  # (the robot runs no such)
    assert "a system's" in capsys.readouterr().err
    assert main(["simulate", "--steps", "5"]) == 1
    assert "--system" in capsys.readouterr().err
    assert main(["simulate", "--system", "lpv2", "--seed", "-1"]) == 1
    assert "--seed must be >= 0" in capsys.readouterr().err


def test_demo_steps_of_a_scenario_is_refused(capsys, tmp_path):
    """Trust, second round, finding 9: `demo --steps 400` with a scenario ran its own 275
    steps without a word. It is refused before any process starts (a scenario has its own
    length), and nothing is written."""
    from services.cli import main

    out = tmp_path / "demo"
    assert main(["demo", "--scenario", "smoke", "--steps", "400", "--out", str(out)]) != 0
    assert "--steps is an option of --system runs" in capsys.readouterr().err
    assert not out.exists()
