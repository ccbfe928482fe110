"""End-to-end tests of the `fsdbench` command line, run as subprocesses.

Every command is `python -m fsdbench.cli ...` with an isolated FSDBENCH_HOME and FSDBENCH_THREADS=1.
Only fast commands are exercised (no dataset build, no training). Most of the cost is the torch import
(~1.5 s CPU per process), so the module-scoped runner starts the COMMANDS of the selected tests up front
on two worker threads, and each test waits for the result of its own command. A test names its
commands with @uses(...) or through a `name` parameter.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

# one xdist worker runs the module: its `cli` fixture starts the module's commands once
pytestmark = pytest.mark.xdist_group("cli")

ENV_NAMES = ("simple2d", "dense2d", "spheres3d", "warehouse")
PANDA_Q = "0,-0.785,0,-2.356,0,1.571,0.785"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
DISC_CENTRE = (-0.433785, 0.333464)  # one of simple2d's fixed discs, radius 0.125
TIMEOUT = 120
WORKERS = 2


def line(a, b, n: int = 32) -> np.ndarray:
    tau = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - tau) * np.asarray(a, dtype=np.float64) + tau * np.asarray(b, dtype=np.float64)


# A segment in free space (clear of every simple2d disc) and one straight through the disc at DISC_CENTRE.
FREE_LINE = line((-0.2, -0.3), (0.3, -0.3))
HIT_LINE = line((DISC_CENTRE[0] - 0.25, DISC_CENTRE[1]), (DISC_CENTRE[0] + 0.25, DISC_CENTRE[1]))

# name -> (arguments, with the test-only plugin distribution on PYTHONPATH). `{data}` is a module-scoped
# directory of input and output files, written by `write_inputs`.
COMMANDS: dict[str, tuple[list[str], bool]] = {
    # in the order of the tests that read them
    "envs": (["envs"], False),
    "planners": (["planners"], False),
    "show-dense2d": (["show", "--env", "dense2d", "--setting", "extra", "--out", "{data}/X.png"], False),
    "show-spheres3d": (["show", "--env", "spheres3d", "--q", PANDA_Q, "--out", "{data}/Y.png"], False),
    "fk": (["fk", "--robot", "panda", "--q", PANDA_Q, "--json"], False),
    "check-batch": (["check", "--env", "simple2d", "--setting", "train", "{data}/batch.npy", "--json"], False),
    "check-single": (["check", "--env", "simple2d", "--setting", "train", "{data}/single.npy", "--json"], False),
    "plan-linear": (["plan", "--method", "linear", "--env", "simple2d", "--start", "-0.9,-0.9",
                     "--goal", "0.9,0.9", "--N", "64", "--samples", "3", "--out", "{data}/Z.npy"], False),
    "eval-space-separated-N": (["eval", "--env", "simple2d", "--methods", "linear", "--N", "64", "1024",
                                "--setting", "train", "--queries", "2", "--samples", "2",
                                "--store", "{data}/store"], False),
    "bad-env": (["show", "--env", "nope"], False),
    "bad-setting": (["show", "--env", "simple2d", "--setting", "bogus"], False),
    "bad-robot": (["fk", "--robot", "bogus", "--q", "1"], False),
    "bad-planner": (["plan", "--method", "nope", "--env", "simple2d", "--start", "0,0", "--goal", "1,1"], False),
    "bad-dof": (["fk", "--robot", "panda", "--q", "1,2"], False),
    "bad-nan-q": (["fk", "--q", "nan,0,0,-1,0,1,0"], False),
    "bad-number": (["fk", "--q", "a,b"], False),
    "check-wrong-dof": (["check", "--env", "simple2d", "{data}/wrong_dof.npy", "--json"], False),
    "check-nan": (["check", "--env", "simple2d", "{data}/nan.npy", "--json"], False),
    "check-missing": (["check", "--env", "simple2d", "{data}/missing.npy", "--json"], False),
    "check-garbage": (["check", "--env", "simple2d", "{data}/garbage.npy", "--json"], False),
    "dataset-contexts-0": (["dataset", "--env", "simple2d", "--contexts", "0"], False),
    "dataset-bad-shard": (["dataset", "--env", "simple2d", "--shard", "3/2"], False),
    "train-bad-profile": (["train", "fsdmp", "--env", "simple2d", "--profile", "bogus"], False),
    "train-not-learned": (["train", "linear", "--env", "simple2d"], False),
    "train-set-unknown": (["train", "fsdmp", "--env", "simple2d", "--set", "bogus=1"], False),
    "train-set-own-option": (["train", "fsdmp", "--env", "simple2d", "--set", "steps=5"], False),
    "train-set-bad-value": (["train", "fsdmp", "--env", "simple2d", "--set", "alpha=x"], False),
    "train-set-not-settable": (["train", "mpd-retrain", "--env", "simple2d", "--set", "lr=1e-4"], False),
    "tune-no-budget": (["tune", "fsdmp", "--env", "simple2d", "--profile", "smoke"], False),
    "tune-sampler-variant": (["tune", "fsdmp-clamp", "--env", "simple2d", "--steps", "5"], False),
    "tune-guidance-unguided": (["tune", "gpmp", "--env", "simple2d", "--guidance"], False),
    "tune-guidance-budget": (["tune", "fsdmp", "--env", "simple2d", "--guidance", "--steps", "5"], False),
    "plot-compute-no-logs": (["plot", "compute", "--env", "simple2d"], False),
    "plan-tag-on-unlearned": (["plan", "--method", "gpmp@set-x", "--env", "simple2d", "--query", "0"], False),
    "train-extra-data-not-taken": (["train", "mpd", "--env", "simple2d", "--extra-data", "x"], False),
    "train-extra-data-missing": (["train", "fsdmp", "--env", "simple2d", "--extra-data", "nope"], False),
    "distill-bad-queries": (["distill", "--env", "simple2d", "--queries", "0"], False),
    "table-missing-store": (["table", "--store", "/no/such/dir"], False),
    "table-no-reproduced-profile": (["table", "--profile", "paper"], False),
    "train-probe-without-set": (["train", "fsdmp", "--env", "simple2d", "--probe", "wide"], False),
    "train-bad-probe-name": (["train", "fsdmp", "--env", "simple2d", "--set", "width=8", "--probe", "a b"], False),
    "bench-bad-section": (["bench", "--only", "checker,gpu"], False),
    "train-device-cuda": (["train", "fsdmp", "--env", "simple2d", "--profile", "smoke", "--device", "cuda"], False),
    "eval-bad-device": (["eval", "--env", "simple2d", "--methods", "linear", "--device", "tpu"], False),
    "eval-bad-executor": (["eval", "--env", "simple2d", "--methods", "linear", "--executor", "dask"], False),
    "eval-reuse-not-a-table": (["eval", "--env", "simple2d", "--methods", "linear", "--queries", "1", "--reuse",
                                __file__], False),
    "reproduce-paper-on-cpu": (["reproduce", "--profile", "paper", "--env", "simple2d", "--methods", "fsdmp"], False),
    "plan-fsdmp-no-model": (["plan", "--method", "fsdmp", "--env", "simple2d", "--query", "0"], False),
    "eval-fsdmp-no-model": (["eval", "--env", "simple2d", "--methods", "fsdmp", "--N", "64", "--setting", "train",
                             "--queries", "1", "--samples", "1", "--store", "{data}/store-none"], False),
    "unknown-option": (["envs", "--bogus"], False),
    "plugin-envs": (["envs"], True),
    "plugin-show": (["show", "--env", "toyenv", "--setting", "train", "--out", "{data}/toy.png"], True),
    "plugin-planners": (["planners"], True),
}

PLUGIN_MODULE = '''
"""A test-only plugin distribution for fsdbench: one environment and one planner."""

from fsdbench.env import Environment
from fsdbench.geometry.primitives import ObstacleSet, Sphere
from fsdbench.planner import Planner


def make_env():
    return Environment("toyenv", "pointmass", ((-1, -1), (1, 1)),
                       ObstacleSet(2, spheres=(Sphere((0, 0), 0.1),)), ObstacleSet(2))


class ToyPlanner(Planner):
    name = "toyplanner"
    description = "test-only toy planner"
'''


def write_inputs(data: Path) -> None:
    data.mkdir(parents=True)
    np.save(data / "batch.npy", np.stack([FREE_LINE, HIT_LINE]))  # [B, N, 2]
    np.save(data / "single.npy", HIT_LINE)  # [N, 2]
    np.save(data / "wrong_dof.npy", np.zeros((2, 10, 3)))
    nan = np.stack([FREE_LINE, FREE_LINE])
    nan[1, 5, 0] = np.nan
    np.save(data / "nan.npy", nan)
    (data / "garbage.npy").write_bytes(np.random.default_rng(0).bytes(256))


def write_plugin(root: Path) -> None:
    """An 'installed' distribution `fsdbench_testenv` (module + dist-info) declaring both plugin kinds."""
    root.mkdir(parents=True)
    (root / "fsdbench_testenv.py").write_text(PLUGIN_MODULE)
    info = root / "fsdbench_testenv-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: fsdbench_testenv\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[fsdbench.envs]\ntoyenv = fsdbench_testenv:make_env\n\n"
        "[fsdbench.planners]\ntoyplanner = fsdbench_testenv:ToyPlanner\n"
    )


class CLI:
    """Runs `python -m fsdbench.cli` in an isolated artifacts home, WORKERS commands at a time."""

    def __init__(self, root: Path):
        self.home, self.data, self.plugin = root / "home", root / "data", root / "plugin"
        self.cwd = root
        self.pool = ThreadPoolExecutor(max_workers=WORKERS)
        self.futures: dict[str, Future] = {}

    def env(self, plugin: bool = False) -> dict:
        env = dict(os.environ)
        env["FSDBENCH_HOME"] = str(self.home)
        env["FSDBENCH_MODELS"] = str(self.home / "no-shipped-models")  # only the work directory's models
        env["FSDBENCH_THREADS"] = "1"
        env["COLUMNS"] = "200"  # keep rich tables from wrapping names
        if plugin:
            env["PYTHONPATH"] = os.pathsep.join(p for p in (str(self.plugin), env.get("PYTHONPATH")) if p)
        return env

    def run_argv(self, argv: list[str], plugin: bool = False) -> subprocess.CompletedProcess:
        return subprocess.run(argv, capture_output=True, text=True, cwd=self.cwd, env=self.env(plugin),
                              timeout=TIMEOUT)

    def submit(self, name: str) -> Future:
        if name not in self.futures:
            args, plugin = COMMANDS[name]
            argv = [sys.executable, "-m", "fsdbench.cli", *(a.format(data=self.data) for a in args)]
            self.futures[name] = self.pool.submit(self.run_argv, argv, plugin)
        return self.futures[name]

    def __call__(self, name: str) -> subprocess.CompletedProcess:
        return self.submit(name).result()


def uses(*names: str):
    """Declare the COMMANDS a test reads, so that the `cli` fixture starts them early."""
    assert all(n in COMMANDS for n in names), names

    def mark(fn):
        fn.cli_commands = names
        return fn

    return mark


def selected_commands(request) -> list[str]:
    wanted = set()
    for item in request.config.collected_items:
        if getattr(item, "module", None) is request.module:
            wanted.update(getattr(item.function, "cli_commands", ()))
            params = getattr(getattr(item, "callspec", None), "params", {})
            if params.get("name") in COMMANDS:
                wanted.add(params["name"])
    return [n for n in COMMANDS if n in wanted]


@pytest.fixture(scope="module")
def cli(tmp_path_factory, request):
    runner = CLI(tmp_path_factory.mktemp("cli"))
    write_inputs(runner.data)
    write_plugin(runner.plugin)
    for name in selected_commands(request):
        runner.submit(name)
    yield runner
    runner.pool.shutdown(wait=True, cancel_futures=True)


def ok(res: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert res.returncode == 0, f"exit {res.returncode}\nstdout:\n{res.stdout}\nstderr:\n{res.stderr}"
    assert "Traceback" not in res.stderr, res.stderr
    return res


def user_error(res: subprocess.CompletedProcess) -> str:
    """A user mistake: exit code 2, one line `error: ...` on stderr, no traceback. Returns the line."""
    assert res.returncode == 2, f"exit {res.returncode}\nstdout:\n{res.stdout}\nstderr:\n{res.stderr}"
    assert "Traceback" not in res.stderr + res.stdout, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, f"expected one line on stderr, got:\n{res.stderr}"
    assert lines[0].startswith("error: "), lines[0]
    return lines[0]


def table_first_column(out: str) -> set[str]:
    return {row.split("│")[1].strip() for row in out.splitlines() if row.count("│") >= 3}


def is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC


# ---- commands that succeed --------------------------------------------------------------------------

def test_top_level_help_is_quick(cli):
    t0 = time.perf_counter()
    res = ok(cli.run_argv([sys.executable, "-m", "fsdbench.cli", "--help"]))
    assert time.perf_counter() - t0 < 15
    for cmd in ("envs", "planners", "show", "fk", "check", "dataset", "train", "plan", "demo"):
        assert cmd in res.stdout


def test_option_help_is_shown_verbatim():
    """Every option's help reaches `--help` as written: rich markup would swallow a bracketed
    lower-case word such as fsdbench[ray] unless it is escaped."""
    import re

    import typer.main
    from typer.testing import CliRunner

    from fsdbench.cli import app

    def squash(text: str) -> str:
        return re.sub(r"[\s│]", "", text)

    group = typer.main.get_command(app)
    runner = CliRunner(env={"COLUMNS": "240"})
    checked = 0
    for name, command in group.commands.items():
        rendered = squash(runner.invoke(app, [name, "--help"]).output)
        for param in command.params:
            if getattr(param, "help", None):
                assert squash(param.help.replace("\\[", "[")) in rendered, (name, param.help)
                checked += 1
    assert checked > 50


def test_help_does_not_import_heavy_modules(cli):
    code = textwrap.dedent("""
        import sys
        sys.argv = ["fsdbench", "--help"]
        from fsdbench.cli import main
        try:
            main()
        except SystemExit as exc:
            assert exc.code in (0, None), exc.code
        heavy = sorted(m for m in ("torch", "pytorch_kinematics", "ompl", "gtsam", "matplotlib") if m in sys.modules)
        print("HEAVY:" + ",".join(heavy))
    """)
    res = ok(cli.run_argv([sys.executable, "-c", code]))
    assert res.stdout.strip().splitlines()[-1] == "HEAVY:"


def test_console_script_entry_point(cli):
    script = Path(sys.executable).parent / "fsdbench"
    if not script.exists():
        pytest.skip("console script not installed next to the interpreter")
    assert "plan" in ok(cli.run_argv([str(script), "--help"])).stdout


@uses("envs")
def test_envs_lists_all_four(cli):
    out = ok(cli("envs")).stdout
    assert set(ENV_NAMES) <= table_first_column(out), out
    assert "pointmass" in out and "panda" in out
    assert "toyenv" not in out  # the test-only plugin is visible only with its distribution on the path


@uses("planners")
def test_planners_lists_linear_and_fsdmp(cli):
    out = ok(cli("planners")).stdout
    assert {"linear", "fsdmp"} <= table_first_column(out), out
    assert "toyplanner" not in out


@uses("show-dense2d")
def test_show_dense2d_extra(cli):
    ok(cli("show-dense2d"))
    assert is_png(cli.data / "X.png")


@uses("show-spheres3d")
def test_show_spheres3d_with_q(cli):
    ok(cli("show-spheres3d"))
    assert is_png(cli.data / "Y.png")


@uses("fk")
def test_fk_panda_json(cli):
    data = json.loads(ok(cli("fk")).stdout)
    assert set(data) == {"links", "spheres"}
    assert data["links"]["panda_link0"] == [0.0, 0.0, 0.0]
    assert data["links"]["panda_link1"] == [0.0, 0.0, 0.333]
    spheres = np.asarray(data["spheres"], dtype=np.float64)
    assert spheres.shape == (44, 4)
    assert np.all(np.isfinite(spheres)) and np.all(spheres[:, 3] > 0)


@uses("check-batch")
def test_check_batch_json(cli):
    assert json.loads(ok(cli("check-batch")).stdout) == {"valid": [True, False], "reason": ["valid", "obstacle"]}


@uses("check-single")
def test_check_single_trajectory_json(cli):
    assert json.loads(ok(cli("check-single")).stdout) == {"valid": [False], "reason": ["obstacle"]}


@uses("plan-linear")
def test_plan_linear(cli):
    assert "/3 valid" in ok(cli("plan-linear")).stdout
    z = np.load(cli.data / "Z.npy")
    assert z.shape == (3, 64, 2)
    assert np.array_equal(z[:, 0], np.full((3, 2), -0.9))
    assert np.array_equal(z[:, -1], np.full((3, 2), 0.9))


@uses("eval-space-separated-N")
def test_eval_takes_space_separated_resolutions(cli):
    """`fsdbench eval --N 64 1024` (the documented usage) evaluates both resolutions."""
    res = ok(cli("eval-space-separated-N"))
    assert sorted(p.name for p in (cli.data / "store/simple2d/train/linear").iterdir()) == ["N1024", "N64"]
    # stdout is a pipe here: one plain line per finished cell, with its rate and ETA, no live bar
    for N in (64, 1024):
        line = next(x for x in res.stdout.splitlines() if x.startswith(f"simple2d linear train N={N}: 2/2 "))
        assert "/s" in line and "ETA" in line


# ---- user mistakes: exit code 2, one line on stderr ---------------------------------------------------

@uses("bad-env")
def test_unknown_env_lists_valid_names(cli):
    msg = user_error(cli("bad-env"))
    assert "'nope'" in msg
    for name in ENV_NAMES:
        assert name in msg


@pytest.mark.parametrize(
    ("name", "expect"),
    [
        ("bad-setting", "'bogus'"),
        ("bad-robot", "'bogus'"),
        ("bad-planner", "'nope'"),
        ("bad-dof", "7 values"),
        ("bad-nan-q", "NaN"),
        ("bad-number", "'a,b'"),
        ("check-wrong-dof", "[2, 10, 3]"),
        ("check-nan", "NaN"),
        ("check-missing", "not found"),
        ("check-garbage", ".npy"),
        ("dataset-contexts-0", "--contexts"),
        ("dataset-bad-shard", "3/2"),
        ("train-bad-profile", "'bogus'"),
        ("train-not-learned", "'linear'"),
        ("train-set-unknown", "weight_decay"),
        ("train-set-own-option", "'steps=5'"),
        ("train-set-bad-value", "'x'"),
        ("train-set-not-settable", "takes no --set"),
        ("tune-no-budget", "--budget-tflop B"),
        ("tune-sampler-variant", "nothing to tune"),
        ("tune-guidance-unguided", "no guidance grid"),
        ("tune-guidance-budget", "trains nothing"),
        ("plot-compute-no-logs", "no training log with valid rates"),
        ("plan-tag-on-unlearned", "no probe models"),
        ("train-extra-data-not-taken", "takes no --extra-data"),
        ("train-extra-data-missing", "no such distilled dataset"),
        ("distill-bad-queries", "--queries must be at least 1"),
        ("table-missing-store", "no results store at /no/such/dir"),
        ("table-no-reproduced-profile", "nothing was reproduced with --profile paper"),
        ("train-probe-without-set", "--probe names the model that --set trains"),
        ("train-bad-probe-name", "a probe name is"),
        ("bench-bad-section", "unknown bench section 'gpu'; valid: all, checker"),
        ("eval-bad-device", "valid: auto | cpu | cuda[:i] | mps"),
        ("eval-bad-executor", "unknown executor 'dask'; valid: local, ray"),
        ("eval-reuse-not-a-table", "not a per-query CSV"),
        ("reproduce-paper-on-cpu", "add --yes to run it here"),
    ],
)
def test_bad_input(cli, name, expect):
    assert expect in user_error(cli(name))


@uses("train-device-cuda")
@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has CUDA")
def test_device_cuda_without_cuda_is_one_line(cli):
    assert "--device cuda: no CUDA device here" in user_error(cli("train-device-cuda"))


@uses("plan-fsdmp-no-model")
def test_plan_learned_without_model_names_train_command(cli):
    assert "fsdbench train fsdmp --env simple2d" in user_error(cli("plan-fsdmp-no-model"))


@uses("eval-fsdmp-no-model")
def test_eval_that_can_run_nothing_is_an_error_naming_the_train_command(cli):
    """An eval whose every cell lacks its model writes nothing: exit 2, not a quiet "0 rows written"."""
    msg = user_error(cli("eval-fsdmp-no-model"))
    assert "nothing to evaluate: simple2d fsdmp train N=64" in msg and "fsdbench train fsdmp --env simple2d" in msg


@uses("unknown-option")
def test_unknown_option_is_usage_error(cli):
    res = cli("unknown-option")
    assert res.returncode == 2
    assert "Traceback" not in res.stderr
    assert "No such option" in res.stderr and "--bogus" in res.stderr


# ---- plugins from a third-party distribution ------------------------------------------------------------

@uses("plugin-envs", "plugin-show")
def test_plugin_env_registered(cli):
    names = table_first_column(ok(cli("plugin-envs")).stdout)
    assert {"toyenv", *ENV_NAMES} <= names
    ok(cli("plugin-show"))
    assert is_png(cli.data / "toy.png")


@uses("plugin-planners")
def test_plugin_planner_registered(cli):
    out = ok(cli("plugin-planners")).stdout
    assert {"toyplanner", "linear", "fsdmp"} <= table_first_column(out)
    assert "test-only toy planner" in out


def test_plot_ablation_restricted_to_the_first_queries(tmp_path, monkeypatch):
    """`fsdbench plot ablation --queries Q` draws valid rate against N from the store's first Q queries."""
    from fsdbench.cli import main
    from fsdbench.evaluation.store import ResultStore

    store = ResultStore(tmp_path / "s")
    for q in range(3):
        for N in (32, 64):
            store.write(dict(env="dense2d", setting="train", method="fsdmp", N=N, query=q, valid=0.5,
                             success=1.0, samples=10, plan_seconds=0.1))
    out = tmp_path / "fig"
    monkeypatch.setattr(sys, "argv", ["fsdbench", "plot", "ablation", "--env", "dense2d", "--store",
                                      str(tmp_path / "s"), "--queries", "2", "--out", str(out), "--query-set", "dataset"])
    with pytest.raises(SystemExit) as exc:
        main()
    assert exc.value.code == 0
    assert (out / "ablation_dense2d.png").stat().st_size > 0
