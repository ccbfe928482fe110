"""Where the units of a long stage run: in this process (`local`) or as Ray tasks (`ray`).

A stage hands an executor a function and its work units (an evaluation's cells split into query
shards, a dataset's contexts) and gets each unit's result back as it finishes; the stage itself
writes the results, so both executors leave the same files. Ray is an optional dependency
(`pip install 'fsdbench[ray]'`); a Ray task whose worker dies is retried (`max_retries`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any

from fsdbench.errors import UserError

EXECUTORS = ("local", "ray")


class LocalExecutor:
    """Every unit in this process, in order."""

    name = "local"

    def map_unordered(self, fn: Callable[[Any], Any], units: Iterable[Any],
                      fresh_process: bool = False) -> Iterator[tuple[Any, Any]]:
        """(unit, fn(unit)) for every unit. `fresh_process` is the Ray executor's; a stage that
        needs it (a dataset's OMPL seeding) runs locally through its own process pool."""
        for unit in units:
            yield unit, fn(unit)


class RayExecutor:
    """Every unit a Ray task on the cluster at `address` (None: a local Ray instance, started here).

    `num_cpus` and `num_gpus` are each task's resource request; a task whose worker process dies
    is started again up to `max_retries` times, and a unit that still fails raises here."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: float = 1, num_gpus: float = 0,
                 max_retries: int = 3, init_options: dict | None = None):
        ray = require_ray()
        if not ray.is_initialized():
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False, **(init_options or {}))
        self.ray = ray
        self.options = {"num_cpus": num_cpus, "num_gpus": num_gpus, "max_retries": max_retries}

    def map_unordered(self, fn: Callable[[Any], Any], units: Iterable[Any],
                      fresh_process: bool = False) -> Iterator[tuple[Any, Any]]:
        """(unit, fn(unit)) for every unit, in the order they finish; with `fresh_process` each task
        runs in a worker process of its own (Ray's max_calls=1)."""
        task = self.ray.remote(max_calls=1)(_apply) if fresh_process else self.ray.remote(_apply)
        remote = task.options(**self.options)
        fn_ref = self.ray.put(fn)  # shipped once, not with every task
        pending = {remote.remote(fn_ref, unit): unit for unit in units}
        while pending:
            done, _ = self.ray.wait(list(pending), num_returns=1)
            ref = done[0]
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.RayTaskError as err:
                if isinstance(err.cause, UserError):  # a user's mistake stays one line
                    raise err.cause from None
                raise
            yield pending.pop(ref), result


def _apply(fn: Callable[[Any], Any], unit: Any) -> Any:
    """A Ray task's body (Ray's tasks are plain functions; `fn` may be any picklable callable)."""
    return fn(unit)


def require_ray():
    """The `ray` module, or a one-line UserError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError("--executor ray needs Ray, an optional dependency: pip install 'fsdbench[ray]' "
                        "(or pip install ray)") from None
    return ray


def make_executor(name: str, address: str | None = None, num_gpus: float = 0) -> LocalExecutor | RayExecutor:
    """The executor `--executor NAME [--ray-address ADDR]` names."""
    if name not in EXECUTORS:
        raise UserError(f"unknown executor '{name}'; valid: {', '.join(EXECUTORS)}")
    if name == "local":
        if address is not None:
            raise UserError("--ray-address is for --executor ray")
        return LocalExecutor()
    return RayExecutor(address, num_gpus=num_gpus)
