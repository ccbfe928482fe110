"""The compute device of the learned stages (`--device auto|cpu|cuda[:i]|mps`).

A command resolves its device once and makes it the process's default device (`use`): models,
training data, samplers, guidance costs and the batched validity checker then create their tensors
there without passing a device around. Random draws are the exception: every generator is a CPU
generator, and `randn`/`rand`/`randint` draw on the CPU and move the result, so one seed gives the
same noise on every device (the GPU check compares a model's CPU and CUDA samples from it).
Results leave the device through `to_numpy`.
"""

from __future__ import annotations

import torch

from fsdbench.errors import UserError

CHOICES = "auto | cpu | cuda[:i] | mps"


def _cuda_count() -> int:
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return bool(mps is not None and mps.is_available())


def available() -> list[str]:
    """The device names this machine offers, CPU last."""
    return [f"cuda:{i}" for i in range(_cuda_count())] + (["mps"] if _mps_available() else []) + ["cpu"]


def resolve(spec: str = "auto") -> torch.device:
    """The device `spec` names on this machine; UserError (one line, the valid names) otherwise."""
    text = (spec or "auto").strip().lower()
    valid_here = ", ".join(["auto", *available()])
    if text == "auto":
        if _cuda_count():
            return torch.device("cuda", torch.cuda.current_device())
        return torch.device("mps") if _mps_available() else torch.device("cpu")
    if text == "cpu":
        return torch.device("cpu")
    if text == "mps":
        if not _mps_available():
            raise UserError(f"--device mps: this machine has no MPS device; valid here: {valid_here}")
        return torch.device("mps")
    if text == "cuda" or text.startswith("cuda:"):
        index = text.partition(":")[2]
        if index and not index.isdigit():
            raise UserError(f"--device '{spec}': a CUDA device is cuda or cuda:<index>; valid here: {valid_here}")
        count = _cuda_count()
        if count == 0:
            build = "a CPU-only build" if torch.version.cuda is None else f"CUDA {torch.version.cuda}, no device visible"
            raise UserError(f"--device {text}: no CUDA device here (torch {torch.__version__}, {build}); "
                            f"valid here: {valid_here}")
        i = int(index) if index else torch.cuda.current_device()
        if i >= count:
            raise UserError(f"--device {text}: this machine has {count} CUDA device(s); valid here: {valid_here}")
        return torch.device("cuda", i)
    raise UserError(f"--device '{spec}': unknown device; valid: {CHOICES}")


def describe(device: torch.device) -> str:
    """'cuda:0 (NVIDIA H100 80GB HBM3)', 'cpu (2 threads)'."""
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    if device.type == "cpu":
        return f"cpu ({torch.get_num_threads()} threads)"
    return str(device)


def use(spec: str = "auto", console=None) -> torch.device:
    """Resolve `spec` and make it the process's default device; say which when `console` is given."""
    device = resolve(spec)
    torch.set_default_device(None if device.type == "cpu" else device)
    if console is not None:
        why = " (auto)" if (spec or "auto").strip().lower() == "auto" else ""
        console.print(f"device: {describe(device)}{why}", markup=False, highlight=False)
    return device


def current() -> torch.device:
    """The device new tensors go to (the CPU unless `use` chose another)."""
    return torch.get_default_device()


def _placed(x: torch.Tensor, device: torch.device | None) -> torch.Tensor:
    target = current() if device is None else device
    return x if x.device == target else x.to(target)


def _source(generator: torch.Generator | None) -> torch.device:
    """Where a draw is made: the generator's device (the CPU for every generator of fsdbench)."""
    return generator.device if generator is not None else torch.device("cpu")


def randn(size, generator: torch.Generator | None = None, dtype: torch.dtype | None = None,
          device: torch.device | None = None) -> torch.Tensor:
    """torch.randn drawn on the generator's device (the CPU), then moved to `device` (default: `current()`)."""
    return _placed(torch.randn(size, generator=generator, dtype=dtype, device=_source(generator)), device)


def rand(size, generator: torch.Generator | None = None, dtype: torch.dtype | None = None,
         device: torch.device | None = None) -> torch.Tensor:
    """torch.rand drawn on the generator's device (the CPU), then moved (see `randn`)."""
    return _placed(torch.rand(size, generator=generator, dtype=dtype, device=_source(generator)), device)


def randint(low: int, high: int, size, generator: torch.Generator | None = None,
            device: torch.device | None = None) -> torch.Tensor:
    """torch.randint drawn on the generator's device (the CPU), then moved (see `randn`)."""
    return _placed(torch.randint(low, high, size, generator=generator, device=_source(generator)), device)


def to_numpy(x: torch.Tensor):
    """A tensor's values as a NumPy array, from any device."""
    return x.detach().cpu().numpy()
