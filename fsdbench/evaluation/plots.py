"""Pictures: environments (2D obstacles, 3D obstacles with the Panda), trajectories over them."""

from __future__ import annotations

import numpy as np

from fsdbench.env import Environment

FIXED_COLOR = "0.55"
EXTRA_COLOR = "tab:red"


def _mpl():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def draw_obstacles_2d(ax, env: Environment, setting: str) -> None:
    from matplotlib.patches import Circle, Rectangle

    groups = [(env.fixed, FIXED_COLOR)] + ([(env.extra, EXTRA_COLOR)] if setting == "extra" else [])
    for obst, color in groups:
        for s in obst.spheres:
            ax.add_patch(Circle(s.center, s.radius, color=color, zorder=1))
        for b in obst.boxes:
            lo = np.array(b.center) - np.array(b.half)
            ax.add_patch(Rectangle(lo, *b.size, color=color, zorder=1))
    (x0, y0), (x1, y1) = env.workspace
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")


def _box_faces(center, size):
    c, h = np.array(center), np.array(size) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h + c
    faces = [[0, 1, 3, 2], [4, 5, 7, 6], [0, 1, 5, 4], [2, 3, 7, 6], [0, 2, 6, 4], [1, 3, 7, 5]]
    return [corners[f] for f in faces]


def draw_obstacles_3d(ax, env: Environment, setting: str) -> None:
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    u, v = np.mgrid[0:2 * np.pi:16j, 0:np.pi:10j]
    groups = [(env.fixed, FIXED_COLOR)] + ([(env.extra, EXTRA_COLOR)] if setting == "extra" else [])
    for obst, color in groups:
        for s in obst.spheres:
            x = s.center[0] + s.radius * np.cos(u) * np.sin(v)
            y = s.center[1] + s.radius * np.sin(u) * np.sin(v)
            z = s.center[2] + s.radius * np.cos(v)
            ax.plot_surface(x, y, z, color=color, alpha=0.5, linewidth=0)
        for b in obst.boxes:
            ax.add_collection3d(Poly3DCollection(_box_faces(b.center, b.size), facecolor=color,
                                                 alpha=0.35, edgecolor="0.3", linewidth=0.3))
    lo, hi = env.workspace
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect([hi[i] - lo[i] for i in range(3)])
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")


def draw_panda(ax, env: Environment, q: np.ndarray, color="tab:blue", spheres=True) -> None:
    import torch

    from fsdbench.geometry.robots import PANDA_ALL_FRAMES

    robot = env.robot
    qt = torch.as_tensor(np.asarray(q, dtype=np.float32))
    links = robot.links(qt)
    chain = np.stack([links[n].cpu().numpy() for n in PANDA_ALL_FRAMES])
    ax.plot(chain[:, 0], chain[:, 1], chain[:, 2], "-o", color=color, markersize=3, linewidth=2)
    if spheres:
        c = robot.spheres(qt).cpu().numpy()
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=(robot.sphere_radii * 400) ** 2 / 10, color=color, alpha=0.25)


def environment_figure(env: Environment, setting: str, q=None, trajs=None, title=None):
    """A figure of the environment; optional robot configuration (Panda) and trajectories."""
    plt = _mpl()
    if env.robot.workspace_dim == 2:
        fig, ax = plt.subplots(figsize=(5, 5))
        draw_obstacles_2d(ax, env, setting)
        if trajs is not None:
            for t in np.asarray(trajs).reshape(-1, *np.asarray(trajs).shape[-2:]):
                ax.plot(t[:, 0], t[:, 1], lw=0.8, alpha=0.7)
        if q is not None:
            ax.plot(*np.asarray(q)[:2], "o", color="tab:blue")
    else:
        fig = plt.figure(figsize=(6, 6))
        ax = fig.add_subplot(projection="3d")
        draw_obstacles_3d(ax, env, setting)
        if q is not None:
            draw_panda(ax, env, q)
        if trajs is not None:
            import torch

            for t in np.asarray(trajs).reshape(-1, *np.asarray(trajs).shape[-2:]):
                ee = env.robot.links(torch.as_tensor(t, dtype=torch.float32))["ee_link"].cpu().numpy()
                ax.plot(ee[:, 0], ee[:, 1], ee[:, 2], lw=0.8, alpha=0.7)
    ax.set_title(title or f"{env.name} ({setting})")
    fig.tight_layout()
    return fig


def cross_resolution_figure(planner, env: Environment, setting: str, start, goal, Ns=(50, 64, 1024, 2000),
                            samples: int = 20, query: int = 0):
    """The paper's cross-resolution figure: one model sampled for one query at several N; valid
    samples in blue, invalid in orange (legend), each panel titled with its valid rate."""
    from matplotlib.lines import Line2D

    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.planner import Problem

    plt = _mpl()
    fig, axes = plt.subplots(1, len(Ns), figsize=(4 * len(Ns), 4.6))
    checker = ValidityChecker(env, setting)
    guided = setting == "extra"
    for ax, N in zip(np.atleast_1d(axes), Ns, strict=True):
        draw_obstacles_2d(ax, env, setting)
        trajs = planner.plan(Problem(env, setting, start, goal), samples, N, guide=guided)
        ok = checker.check(trajs).valid
        for t, v in zip(trajs, ok, strict=True):
            ax.plot(t[:, 0], t[:, 1], lw=0.8, color="tab:blue" if v else "tab:orange", alpha=0.8)
        ax.plot(*start, "go")
        ax.plot(*goal, "r*", markersize=10)
        ax.set_title(f"N={N}: {ok.mean():.0%} valid")
    handles = [Line2D([], [], color="tab:blue", label="valid sample"),
               Line2D([], [], color="tab:orange", label="invalid sample"),
               Line2D([], [], color="g", marker="o", ls="", label="start"),
               Line2D([], [], color="r", marker="*", ls="", markersize=10, label="goal")]
    fig.legend(handles=handles, loc="lower center", ncol=4, frameon=False)
    fig.suptitle(f"{planner.name} on {env.name}, {setting} setting{' (guided)' if guided else ''}, query {query}: "
                 f"one model sampled at every N")
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    return fig


def valid_vs_N_figure(curves: dict[str, dict[int, float]], title: str):
    """Valid rate against N (log scale) for several methods: {method: {N: valid %}}."""
    plt = _mpl()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, c in curves.items():
        if c:
            ns = sorted(c)
            ax.plot(ns, [c[n] for n in ns], "o-", label=name)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("N (waypoints)")
    ax.set_ylabel("valid rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    return fig


def compute_curve(records: list[dict], N: int = 64) -> list[tuple[float, float, float]]:
    """A training log's learning curve as (training TFLOP, training minutes, valid %) at N, one
    point per evaluation-hook record that counted its FLOPs."""
    key = f"val_valid_N{N}"
    return [(r["flops"] / 1e12, r["train_seconds"] / 60, 100 * r[key]) for r in records
            if key in r and r.get("flops")]


def compute_figure(curves: dict[str, list[tuple[float, float, float]]], references: dict[str, float],
                   title: str, N: int = 64):
    """Valid rate on the validation queries against training compute (log TFLOP) and against training
    minutes: one line per learned planner, its collision-aware `-cl` variant dashed in the same
    colour; the planners that train nothing (`references`: name -> valid %) as horizontal lines."""
    from fsdbench.registry import split_method

    def base_of(name: str) -> str:  # "fsdmp@curve", "fsdmp-cl" -> "fsdmp": one colour per planner
        return split_method(name)[0].removesuffix("-cl")

    plt = _mpl()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5), sharey=True)
    bases = sorted({base_of(name) for name in curves})
    for name, pts in curves.items():
        if not pts:
            continue
        base = base_of(name)
        dashed = split_method(name)[0].endswith("-cl")
        style = dict(color=f"C{bases.index(base) % 10}", linestyle="--" if dashed else "-", marker="o",
                     markersize=3, label=name)
        a1.plot([p[0] for p in pts], [p[2] for p in pts], **style)
        a2.plot([p[1] for p in pts], [p[2] for p in pts], **style)
    for j, (name, valid) in enumerate(references.items()):
        for ax in (a1, a2):
            ax.axhline(valid, color="0.3", linestyle=(":", "-.")[j % 2], linewidth=1, label=name if ax is a1 else None)
    a1.set_xscale("log")
    a1.set_xlabel("training compute (TFLOP, forward + backward)")
    a2.set_xlabel("training time on this machine (min)")
    a1.set_ylabel(f"valid rate at N={N}, validation queries (%)")
    a1.set_ylim(0, 103)  # a planner at 100 % stays visible above the frame's edge
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    h, labels = a1.get_legend_handles_labels()
    fig.legend(h, labels, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, frameon=False)
    return fig


def learning_curve_figure(logs: dict[str, list[dict]]):
    """Validation valid rate at N=64 and N=1024 (and the validation loss) against training time."""
    plt = _mpl()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(9, 3.5))
    for j, (name, recs) in enumerate(logs.items()):
        color = f"C{j % 10}"  # one colour per model in both panels, so one legend serves both
        # a model tied to its training grid (mpd, mpd-retrain) logs its own N only
        keys = sorted({k for r in recs for k in r if k.startswith("val_valid_N")}, key=lambda k: int(k[11:]))
        styles = ("o-", "s--", "^:", "v-.")
        for i, key in enumerate(keys):  # styles repeat rather than drop a fifth resolution
            pts = [r for r in recs if key in r]
            a1.plot([r["train_seconds"] / 60 for r in pts], [100 * r[key] for r in pts], styles[i % len(styles)],
                    color=color, label=f"{name} N={key[11:]}")
        vl = [r for r in recs if r.get("val_loss") is not None]
        if vl:
            # labelled here only for a model with no valid-rate curve (trained without --eval-every)
            a2.plot([r["train_seconds"] / 60 for r in vl], [r["val_loss"] for r in vl], color=color,
                    label=None if keys else name)
    a1.set_xlabel("training time (min)")
    a1.set_ylabel("valid rate on validation queries (%)")
    a1.set_ylim(0, 100)
    a2.set_xlabel("training time (min)")
    a2.set_ylabel("validation loss (each method's own target)")
    a2.set_yscale("log")
    fig.tight_layout()
    # below the panels: probe names (`fsdmp@set-...`) are long enough to cover the curves inside them
    h1, l1 = a1.get_legend_handles_labels()
    h2, l2 = a2.get_legend_handles_labels()
    fig.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, frameon=False)
    return fig
