"""The GPU check (`make gpu-check`, or `python -m fsdbench.gpu_check`): what a CUDA machine must
show before a paper-profile run is worth its hours.

With CUDA, in this order (about 8 minutes on one H100):
  1. the tests marked `gpu` (tests/test_device.py);
  2. 200 training steps of every learned planner at the paper profile's Panda shapes, with step times;
  3. 100 samples at N=64 and N=1024, prior and guided, of the shipped fsdmp model of a point-mass
     and a Panda environment (a freshly initialised model where none is shipped);
  4. one model's CPU and CUDA samples from the same noise, each from its own `fsdbench plan`
     process: the largest difference, against the tolerance `SAMPLE_TOLERANCE`.
Without CUDA it says so, runs steps 2 and 3 at smoke size on the CPU for one planner of each
sampler family (`CPU_PART`) and exits 0.

It needs only torch, pytorch-kinematics and the scientific stack (no OMPL, GTSAM or python-fcl):
nothing learned imports them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

#: largest |CPU − CUDA| (radians or metres) of samples from the same noise: float32 products in
#: another order (cuBLAS, TF32 off) drift by ~1e-6 per network call, over 25 sampler steps
SAMPLE_TOLERANCE = 1e-3
LEARNED = ("fsdmp", "fsdmp-cl", "fsdmp-fno", "fsdmp-white", "fsdmp-unet", "mpd", "mpd-cl", "mpd-retrain",
           "mpd-spline", "mpd-spline-cl")
#: the planners of the CPU part: one per sampler family
CPU_PART = ("fsdmp", "mpd", "mpd-spline")


def _say(text: str) -> None:
    print(text, flush=True)


def gpu_tests() -> bool:
    """The tests marked `gpu`, in a pytest of their own."""
    here = Path(__file__).resolve().parent.parent
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider",
                          str(here / "tests" / "test_device.py")], cwd=here)
    return res.returncode == 0


def training_steps(names: tuple[str, ...], steps: int, profile: str | None, env_name: str, batch: int) -> bool:
    """`steps` timed training steps of every learned planner (`fsdbench bench`'s step), eager: the
    training loop compiles FSD-MP's network, a compile of 10-60 s per model that ten planners'
    worth would take most of the check's minutes."""
    from fsdbench.evaluation.bench import training_N, training_step
    from fsdbench.registry import get_planner_class

    ok = True
    for name in names:
        cls = get_planner_class(name)
        t0 = time.perf_counter()
        try:
            r = training_step(name, env_name, batch=batch, N=training_N(cls), repeats=steps, compile=False,
                              profile=profile)
        except Exception as exc:  # report every planner, then fail
            _say(f"  {name:14s} FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            ok = False
            continue
        _say(f"  {name:14s} {r['step_ms']:8.2f} ms/step  {r['gflops']:9.1f} GFLOP/s  {r['params']:>10,} params  "
             f"{r['precision']}{' compiled' if r['compiled'] else ''}  ({time.perf_counter() - t0:.0f} s)")
    return ok


def sampling(samples: int, env_names: tuple[str, ...], Ns: tuple[int, ...]) -> bool:
    """Seconds for `samples` samples per (env, prior | guided, N) of fsdmp (`fsdbench bench`'s timing)."""
    from fsdbench.evaluation.bench import planning_times

    ok = True
    with tempfile.TemporaryDirectory(prefix="fsdbench-gpu-check-") as tmp:
        for env_name in env_names:
            try:
                t = planning_times("fsdmp", env_name, Ns, samples=samples, repeats=1, untrained_dir=Path(tmp))
            except Exception as exc:
                _say(f"  {env_name}: FAILED: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
                ok = False
                continue
            cells = ", ".join(f"{'guided' if g else 'prior'} N={n}: {t[(g, n)]:.2f} s"
                              for g in (False, True) for n in Ns if (g, n) in t)
            _say(f"  {env_name}{' (untrained model)' if t['untrained'] else ''}: {cells}")
    return ok


def same_noise(devices: tuple[str, str], env_name: str = "spheres3d", samples: int = 20) -> bool:
    """One model's samples on two devices from the same seed, each from a `fsdbench plan` process."""
    with tempfile.TemporaryDirectory(prefix="fsdbench-gpu-check-") as tmp:
        outs = []
        for dev in devices:
            out = Path(tmp) / f"{dev.replace(':', '')}.npy"
            cmd = [sys.executable, "-m", "fsdbench.cli", "plan", "--method", "fsdmp", "--env", env_name,
                   "--query", "0", "--samples", str(samples), "--N", "64", "--no-guide", "--seed", "0",
                   "--device", dev, "--out", str(out)]
            res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "FSDBENCH_HOME": tmp})
            if res.returncode != 0:
                _say(f"  plan --device {dev} FAILED: {(res.stderr or res.stdout).strip().splitlines()[-1:]}")
                return False
            _say(f"  {res.stdout.strip().splitlines()[-1]}")
            outs.append(np.load(out))
    diff = float(np.abs(outs[0] - outs[1]).max())
    ok = diff <= SAMPLE_TOLERANCE
    _say(f"  largest |{devices[0]} - {devices[1]}| over {samples} samples: {diff:.2e} "
         f"(tolerance {SAMPLE_TOLERANCE:g}): {'ok' if ok else 'FAILED'}")
    return ok


def main() -> int:
    from fsdbench import device
    from fsdbench.runtime import torch_setup

    torch = torch_setup()
    t0 = time.perf_counter()
    cuda = torch.cuda.is_available()
    _say(f"torch {torch.__version__}; CUDA {'available: ' + torch.cuda.get_device_name(0) if cuda else 'not available'}")
    if not cuda:
        _say("no CUDA device: the GPU part (gpu tests, paper-shape steps, CPU-vs-CUDA samples) is skipped; "
             "the CPU part runs the same steps at smoke size")
    device.use("cuda" if cuda else "cpu")
    results = {}
    if cuda:
        _say("1. tests marked gpu")
        results["gpu tests"] = gpu_tests()
    names, steps, profile, batch, env_name = (LEARNED, 200, "paper", 128, "spheres3d") if cuda else \
        (CPU_PART, 2, None, 4, "simple2d")
    _say(f"2. {steps} training steps of {'every learned planner' if cuda else ', '.join(names)} on {env_name}, "
         f"batch {batch} ({'paper' if cuda else 'cpu'} profile shapes)")
    results["training"] = training_steps(names, steps, profile, env_name, batch)
    n = 100 if cuda else 4
    _say(f"3. {n} samples, prior and guided, N = 64 and 1024")
    results["sampling"] = sampling(n, ("dense2d", "spheres3d") if cuda else ("simple2d",), (64, 1024))
    if cuda:
        _say("4. CPU and CUDA samples from the same noise")
        results["same noise"] = same_noise(("cpu", "cuda"))
    failed = [k for k, v in results.items() if not v]
    _say(f"gpu-check: {'FAILED: ' + ', '.join(failed) if failed else 'all passed'} "
         f"({time.perf_counter() - t0:.0f} s{'' if cuda else ', CPU part only'})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
