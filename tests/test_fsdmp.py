"""FSD-MP: DST-FNO resolution behaviour, endpoints, band-limiting, training, resume, guidance."""

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from fsdbench import spectral
from fsdbench.diffusion.function_space import FSDConfig, FunctionSpaceDiffusion
from fsdbench.diffusion.guidance import GuideConfig, TrajectoryCost
from fsdbench.diffusion.sampling import ddim_sample
from fsdbench.errors import UserError
from fsdbench.nn.fno import SpectralOperator
from fsdbench.planner import Planner
from fsdbench.registry import get_env, get_planner_class

SMALL = dict(modes=8, width=16, layers=2, projection=32, time_embed=16)


def _model(**kw):
    cfg = asdict(FSDConfig(**{**SMALL, **kw}))
    return FunctionSpaceDiffusion(2, cfg, [-1.0, -1.0], [1.0, 1.0]).eval()


@pytest.mark.parametrize("n_fine", [1009, 1024])
def test_dst_fno_agrees_across_resolutions(n_fine):
    """A band-limited input at N=64 and at a fine N gives outputs that agree at the shared tau.

    Pointwise layers commute with sampling; the spectral layers see the same leading sine
    coefficients at both resolutions up to the trapezoid error on the GELU-generated harmonics.
    Shared points: every 16th at N=1009 (1008 = 16*63); j in {0, 21, 42, 63} at N=1024.
    Tolerance 5e-3 relative to the output scale."""
    torch.manual_seed(0)
    net = SpectralOperator(2, 2, cond_dim=4, width=16, layers=3, modes=8).eval()
    b = torch.randn(3, 6, 2) / torch.arange(1, 7)[None, :, None] ** 2
    cond = torch.randn(3, 4)
    outs = {}
    for N in (64, n_fine):
        with torch.no_grad():
            outs[N] = net(spectral.dst_synth(b, N), spectral.grid(N), cond)
    j = torch.arange(64)
    shared = (j * (n_fine - 1)) % 63 == 0
    a, c = outs[64][:, shared], outs[n_fine][:, (j[shared] * (n_fine - 1)) // 63]
    assert shared.sum() >= 4
    assert ((a - c).abs().max() / outs[64].abs().max()) < 5e-3


def test_fft_variant_endpoints_free_dst_variant_zero_end():
    torch.manual_seed(0)
    m_dst, m_fft = _model(), _model(basis="fft")
    b = torch.randn(4, 8, 2) * 0.1
    t = torch.full((4,), 0.5)
    q = torch.zeros(4, 2)
    for m in (m_dst, m_fft):
        tau = spectral.grid(64)
        out = m.net(m.net_input(b, q, q, tau), tau, m.condition(q, q, t))
        if m is m_fft:
            assert out[:, [0, -1]].abs().max() > 1e-4  # the periodic basis does not force zero ends
    # after reconstruction every FSD trajectory has exact endpoints, whatever the backbone
    q_s, q_g = torch.tensor([[-0.5, 0.2]]), torch.tensor([[0.7, -0.3]])
    for N in (3, 50, 64, 1024, 2000):
        x = m_dst.to_trajectory(torch.randn(1, 8, 2), q_s, q_g, N)
        assert torch.equal(x[:, 0], q_s) and torch.equal(x[:, -1], q_g)


@pytest.mark.parametrize("N", [3, 50, 64, 1024, 2000])
def test_sample_endpoints_exact(N):
    torch.manual_seed(0)
    m = _model()
    q_s = torch.tensor([[-0.8, -0.7]]).expand(5, 2)
    q_g = torch.tensor([[0.6, 0.9]]).expand(5, 2)
    x = ddim_sample(m, q_s, q_g, N, steps=4)
    assert x.shape == (5, N, 2)
    assert torch.equal(x[:, 0], q_s) and torch.equal(x[:, -1], q_g)


def test_high_mode_energy_bounded_by_data(smoke_simple2d, monkeypatch):
    """Samples at N=1024 from the trained smoke model carry no more energy above mode K than the
    training data (tolerance: data energy + 1e-6 in normalised units, per unit tau)."""
    home, root = smoke_simple2d
    monkeypatch.setenv("FSDBENCH_HOME", str(home))
    cls = get_planner_class("fsdmp")
    cls.train("simple2d", profile="smoke", steps=30, progress=False)
    env = get_env("simple2d")
    from fsdbench.data import dataset as ds
    from fsdbench.planner import Problem

    data = ds.load(root)
    planner = cls(env)
    K = planner.load().cfg.modes
    x = planner.plan(Problem(env, "train", data.start[0], data.goal[0]), 20, 1024)

    def high_energy(trajs, n_modes):
        t = torch.as_tensor(trajs)
        xt = spectral.zero_end(t, t[:, 0], t[:, -1])
        b = spectral.dst_coeffs(xt, n_modes)
        return float((b[:, K:] ** 2).sum(dim=(1, 2)).mean() / 2)

    data_e = high_energy(data.trajs.astype(np.float64), 62)
    sample_e = high_energy(x, 200)
    assert sample_e <= data_e + 1e-6, (sample_e, data_e)


def test_training_lowers_val_loss_and_resume_is_exact(smoke_simple2d, tmp_path, monkeypatch):
    import json
    import shutil

    from fsdbench.diffusion.checkpoint import load_checkpoint

    home, _ = smoke_simple2d
    cls = get_planner_class("fsdmp")
    runs = {}
    for name, stops in (("full", [None]), ("resumed", [20, None])):
        w = tmp_path / name
        shutil.copytree(home / "datasets", w / "datasets")
        monkeypatch.setenv("FSDBENCH_HOME", str(w))
        for stop in stops:  # an interruption at step 20, then the same command again
            path = cls.train("simple2d", profile="smoke", steps=40, progress=False, stop_at_step=stop, **SMALL)
        runs[name] = load_checkpoint(path)
    a, b = runs["full"]["state_dict"], runs["resumed"]["state_dict"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6)
    log = [json.loads(line) for line in (tmp_path / "full/models/fsdmp/simple2d/log.jsonl").read_text().splitlines()]
    assert log[-1]["val_loss"] < log[0]["val_loss"], log
    from fsdbench.diffusion.training import resolve_precision

    # the checkpoint and the log say which precision the steps ran at ("auto": this CPU's)
    assert runs["full"]["training_precision"] == runs["resumed"]["training_precision"] == resolve_precision("auto")
    assert log[-1]["precision"] == resolve_precision("auto")
    # the same command on other data (here the first 3 contexts) refuses to resume that checkpoint
    with pytest.raises(UserError, match="was trained on .*this run's data are .*3ctx"):
        cls.train("simple2d", profile="smoke", steps=40, progress=False, contexts=3, **SMALL)
    # ... and so does the same command with another seed (a second seed needs its own workdir)
    with pytest.raises(UserError, match="trained with seed 0, this run asks for seed 1"):
        cls.train("simple2d", profile="smoke", steps=40, progress=False, seed=1, **SMALL)



def test_set_overrides_reach_a_tagged_probe_model(smoke_simple2d, tmp_path, monkeypatch):
    """`fsdbench train --set` values are typed by the config field they set, land in the saved
    model and training configs, and the probe trains into its own directory."""
    import shutil

    from fsdbench.config import parse_settings, settings_tag
    from fsdbench.diffusion.checkpoint import load_checkpoint
    from fsdbench.diffusion.function_space import FSDConfig
    from fsdbench.diffusion.training import TrainConfig

    pairs = ["alpha=0.75", "weight_decay=0.1", "white=false", "clearance_scales=0.05,0.2"]
    model_over, train_over = parse_settings(pairs, FSDConfig, TrainConfig)
    assert model_over == {"alpha": 0.75, "white": False, "clearance_scales": (0.05, 0.2)}
    assert train_over == {"weight_decay": 0.1}
    with pytest.raises(UserError, match="KEY one of"):
        parse_settings(["seed=3"], FSDConfig, TrainConfig, exclude=("seed",))
    home, _ = smoke_simple2d
    shutil.copytree(home / "datasets", tmp_path / "datasets")
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path))
    tag = settings_tag(pairs[:2])
    assert settings_tag([*pairs[:2], "compile=false"]) == tag  # how steps run names no probe
    path = get_planner_class("fsdmp").train("simple2d", profile="smoke", steps=3, progress=False,
                                            train_overrides=train_over, tag=tag, alpha=0.75,
                                            **SMALL)
    assert path.parent == tmp_path / "models" / "fsdmp" / "simple2d-set-alpha0.75-weight_decay0.1"
    ck = load_checkpoint(path)
    assert ck["init_args"]["config"]["alpha"] == 0.75 and ck["train_config"]["weight_decay"] == 0.1
    assert not (tmp_path / "models" / "fsdmp" / "simple2d").exists()


def test_a_probe_model_is_evaluated_and_tabled_under_its_tag(smoke_simple2d, tmp_path, monkeypatch):
    """`fsdmp@<tag>` selects the probe model that `train --set` wrote: its rows are stored under that
    method name, never over the default model's, with the same settings id as the untagged planner
    (the checkpoint id tells the models apart), and Table I shows it, on request, in the probe
    block. A tag on a planner without probe models is a clear error."""
    import shutil

    from fsdbench.evaluation.runner import EvalSpec, parse_methods, run
    from fsdbench.evaluation.store import ResultStore
    from fsdbench.evaluation.tables import aggregate, benchmark_table, compare_table
    from fsdbench.registry import make_planner

    home, _ = smoke_simple2d
    shutil.copytree(home / "datasets", tmp_path / "datasets")
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path))
    spec = "fsdmp@set-width16"
    path = get_planner_class("fsdmp").train("simple2d", profile="smoke", steps=2, progress=False,
                                            tag="set-width16", **SMALL)
    env = get_env("simple2d")
    planner = make_planner(spec, env)
    assert planner.checkpoint_path == path
    assert planner.settings_id(False) == get_planner_class("fsdmp")(env).settings_id(False)
    with pytest.raises(UserError, match="no trained fsdmp model.*set-width32"):
        make_planner("fsdmp@set-width32", env).load()
    for bad in ("gpmp@x", "mpd-retrain@x"):
        with pytest.raises(UserError, match="no probe models"):
            parse_methods(bad)
    store = ResultStore(tmp_path / "store")
    out = run(EvalSpec(["simple2d"], parse_methods(spec), ["train"], [64], queries=1, samples=2), store,
              progress=False)
    assert out["written"] == 1
    rows = store.rows()
    assert rows.method.tolist() == [spec] and rows.checkpoint_id.iloc[0] == planner.checkpoint_id
    agg = aggregate(rows)
    assert "probe" not in benchmark_table(agg) and compare_table(agg).empty  # probes stay out by default
    table = benchmark_table(agg, include_probes=True)["probe"]
    assert table.Method.tolist() == [spec] and table.Env.tolist() == ["Simple2D"]


def test_a_killed_training_resumes_from_its_timed_checkpoint(tmp_path, monkeypatch):
    """With wall-time checkpoints (here after every step) a run killed between the step-count
    checkpoints resumes from its last step and ends where an uninterrupted run ends; log records
    written after the checkpoint it resumes from are dropped, so the log has one record per step."""
    import json

    from fsdbench.diffusion import training
    from fsdbench.diffusion.checkpoint import load_checkpoint

    g = torch.Generator().manual_seed(0)
    data = {"b0": torch.randn(48, 8, 2, generator=g) * 0.3, "q_s": torch.rand(48, 2, generator=g) - 0.5,
            "q_g": torch.rand(48, 2, generator=g) - 0.5}
    val = {k: v[:8] for k, v in data.items()}
    cfg = training.TrainConfig(steps=12, batch_size=8, warmup=2, ema_warmup=2, val_every=1,
                               checkpoint_every=1000, checkpoint_seconds=0.0, compile=False)
    meta = {"dataset_id": "synthetic"}

    def fresh():
        torch.manual_seed(0)
        return _model().train()

    full = load_checkpoint(training.train(fresh(), data, val, cfg, tmp_path / "full", meta, progress=False))
    step_fn, calls = training.train_step, []

    def killed_at_8(*a, **k):
        calls.append(1)
        if len(calls) == 8:
            raise KeyboardInterrupt
        return step_fn(*a, **k)

    monkeypatch.setattr(training, "train_step", killed_at_8)
    with pytest.raises(KeyboardInterrupt):
        training.train(fresh(), data, val, cfg, tmp_path / "cut", meta, progress=False)
    assert load_checkpoint(tmp_path / "cut" / "last.pt")["step"] == 7
    with open(tmp_path / "cut" / "log.jsonl", "a") as f:  # a record past the checkpoint (no timed one)
        f.write(json.dumps({"step": 9, "loss": 1.0}) + "\n")
    monkeypatch.setattr(training, "train_step", step_fn)
    resumed = load_checkpoint(training.train(fresh(), data, val, cfg, tmp_path / "cut", meta, progress=False))
    for k, v in full["state_dict"].items():
        torch.testing.assert_close(v, resumed["state_dict"][k], rtol=0, atol=1e-6)
    steps = [json.loads(line)["step"] for line in (tmp_path / "cut" / "log.jsonl").read_text().splitlines()]
    assert steps == list(range(1, 13))

def test_chain_started_from_data_runs_only_the_remaining_steps():
    model = _model()
    calls = []
    predict = model.predict
    model.predict = lambda *a, **k: calls.append(1) or predict(*a, **k)
    q_s, q_g = torch.tensor([[-0.5, -0.5]] * 3), torch.tensor([[0.5, 0.5]] * 3)
    clean = torch.zeros(3, SMALL["modes"], 2)
    out = ddim_sample(model, q_s, q_g, 50, steps=10, eta=1.0, start=(clean, 7),
                      generator=torch.Generator().manual_seed(0))
    assert len(calls) == 3 and out.shape == (3, 50, 2)
    torch.testing.assert_close(out[:, 0], q_s, rtol=0, atol=1e-6)
    torch.testing.assert_close(out[:, -1], q_g, rtol=0, atol=1e-6)


def test_diagnostics_on_a_smoke_model(smoke_simple2d, monkeypatch):
    from fsdbench.evaluation import diagnostics

    home, _ = smoke_simple2d
    monkeypatch.setenv("FSDBENCH_HOME", str(home))
    cls = get_planner_class("fsdmp")
    cls.train("simple2d", profile="smoke", steps=30, progress=False)
    planner = cls(get_env("simple2d"))
    x, q_s, q_g = diagnostics.training_paths(planner, 10)
    assert x.shape == (10, 64, 2)
    chain = diagnostics.chain_from_data(planner, x, q_s, q_g, [0, 24], steps=25, eta=1.0)
    assert [r["start_step"] for r in chain] == [0, 24] and all(0 <= r["valid"] <= 1 for r in chain)
    errors = diagnostics.denoising_error(planner, x, q_s, q_g, [0.01, 0.5])
    # the noisy input's error grows with t; both are finite
    assert errors[0]["input_error"] < errors[1]["input_error"]
    assert all(np.isfinite(r["x0_error"]) for r in errors)


def test_guidance_lowers_collision_cost():
    """On a hand-made problem (a straight start-goal line through a disc), guided samples of an
    untrained model collide less than unguided ones from the same noise."""
    torch.manual_seed(0)
    env = get_env("simple2d")
    m = _model()
    q_s = torch.tensor([[-0.7, 0.3334]]).expand(16, 2).contiguous()
    q_g = torch.tensor([[-0.1, 0.3334]]).expand(16, 2).contiguous()  # through disc 0 at (-0.434, 0.333)
    cost = TrajectoryCost(env, "train", margin=0.03)
    g = GuideConfig(weight=1.0, start_fraction=1.0, inner_steps=5, extra_steps=10)
    plain = ddim_sample(m, q_s, q_g, 64, steps=5, generator=torch.Generator().manual_seed(1))
    guided = ddim_sample(m, q_s, q_g, 64, steps=5, cost=cost, guide=g, generator=torch.Generator().manual_seed(1))
    assert cost(guided).mean() < 0.5 * cost(plain).mean()



def test_guide_steps_only_the_samples_still_moving_with_the_same_result():
    """_guide drops a sample from its batch once its cost gradient is zero; every sample ends where
    the plain loop (each step moving the whole batch) puts it, and a collision-free one stays put."""
    from fsdbench.diffusion.sampling import _guide

    torch.manual_seed(0)
    env = get_env("simple2d")
    m = _model()
    q_s = torch.tensor([[-0.7, 0.3334], [-0.7, 0.3334], [-0.9, -0.9], [-0.7, 0.3334]])
    q_g = torch.tensor([[-0.1, 0.3334], [-0.1, 0.3334], [-0.8, -0.9], [-0.1, 0.3334]])  # sample 2 is clear
    cost = TrajectoryCost(env, "train", margin=0.03)
    g = GuideConfig(weight=1.0, clip=0.05)
    b0 = torch.randn(4, m.cfg.modes, 2) * 0.01
    assert cost(m.to_trajectory(b0, q_s, q_g, 64))[2] == 0 and (cost(m.to_trajectory(b0, q_s, q_g, 64)) > 0).sum() == 3

    plain = b0.clone()
    for _ in range(12):
        with torch.enable_grad():
            b = plain.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(cost(m.to_trajectory(b, q_s, q_g, 64)).sum(), b)
        step = m.prior.precondition(-grad, wrt="coeffs")
        step = step * (g.clip / step.flatten(1).norm(dim=1).clamp_min(1e-12)).clamp(max=1.0)[:, None, None]
        plain = plain + g.weight * step
    out = _guide(m, b0, q_s, q_g, 64, cost, g, 12)
    assert torch.equal(out, plain)
    assert torch.equal(out[2], b0[2])


def test_joint_limit_hinge_keeps_guided_samples_inside_the_limits():
    """The joint-limit term of the guidance cost is zero inside [lo + ε, hi − ε] and its gradient
    pulls a configuration that is past a limit back inside."""
    env = get_env("simple2d")
    cost = TrajectoryCost(env, "train", margin=0.03, limits_weight=1.0, limits_margin=0.05)
    plain = TrajectoryCost(env, "train", margin=0.03)
    hi = float(env.robot.q_upper[0])
    x = torch.zeros(2, 8, 2)
    x[1, 3:5, 0] = hi + 0.1  # two waypoints past the upper limit of joint 0
    x.requires_grad_(True)
    extra = cost(x) - plain(x)
    assert extra[0].item() == 0.0  # inside: the hinge adds nothing
    # the hinge integrand is relu(q − hi + ε) = 0.15 at 2 of 8 waypoints
    assert abs(extra[1].item() - 0.15 * 2 / 8) < 1e-6
    (g,) = torch.autograd.grad(extra.sum(), x)
    assert (g[1, 3:5, 0] > 0).all() and g[0].abs().sum() == 0  # descent lowers q back inside


def test_guidance_cost_grid_is_independent_of_N():
    """With a fixed guidance grid a guide step does not depend on the sampling resolution: the
    same clean estimate moves to the same coefficients at N=64 and at N=1024."""
    torch.manual_seed(0)
    env = get_env("simple2d")
    m = _model()
    q_s = torch.tensor([[-0.7, 0.3334]]).expand(4, 2).contiguous()
    q_g = torch.tensor([[-0.1, 0.3334]]).expand(4, 2).contiguous()
    cost = TrajectoryCost(env, "train", margin=0.03)
    g = GuideConfig(weight=1.0, inner_steps=2, extra_steps=2, grid=64)
    assert g.cost_grid(1024) == 64 and g.cost_grid(32) == 32 and GuideConfig().cost_grid(1024) == 1024
    b0 = torch.randn(4, m.cfg.modes, 2) * 0.1
    from fsdbench.diffusion.sampling import _guide

    at64 = _guide(m, b0, q_s, q_g, 64, cost, g, 2)
    at1024 = _guide(m, b0, q_s, q_g, 1024, cost, g, 2)
    assert torch.allclose(at64, at1024)
    # later guidance fields at their defaults leave a planner's settings (and stored rows) unchanged
    keep = Planner.without_later_defaults
    assert set(keep(asdict(GuideConfig()), GuideConfig.LATER_FIELDS)) == \
        set(asdict(GuideConfig())) - set(GuideConfig.LATER_FIELDS)
    assert "grid" in keep(asdict(GuideConfig(grid=128)), GuideConfig.LATER_FIELDS)


def test_the_training_loops_collision_term_costs_low_noise_estimates():
    """The shared loop's collision term adds weight × the training cost of x̂₀ for samples with
    t < tmax: nothing when no sample qualifies (tmax = 0), a positive term when x̂₀ crosses an
    obstacle; the same x̂₀ and cost by hand give the same term; without the cost it refuses."""
    from fsdbench.diffusion import training

    env = get_env("simple2d")
    cost = TrajectoryCost(env, "train", 0.02)
    q_s, q_g = torch.tensor([[-0.9, -0.9]]).repeat(8, 1), torch.tensor([[0.9, 0.9]]).repeat(8, 1)
    batch = {"b0": torch.zeros(8, SMALL["modes"], 2), "q_s": q_s, "q_g": q_g}  # the diagonal: crosses discs
    m = _model().train()
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    with torch.no_grad():
        plain = float(training.step_loss(m, batch, g()))
        for tmax in (0.0, 1.0):
            cfg = training.TrainConfig(collision_weight=10.0, collision_tmax=tmax)
            with_term = float(training.step_loss(m, batch, g(), cfg, cost))
            if tmax == 0.0:
                assert with_term == pytest.approx(plain, abs=1e-7)
        assert with_term > plain + 1e-3
        loss, est = m.loss(**batch, generator=g(), estimate=True)
        by_hand = 10.0 * cost(est.positions(est.t < 1.0)).sum() / 8
        assert with_term == pytest.approx(float(loss + by_hand), rel=1e-6)
    with pytest.raises(UserError, match="training setting's cost"):
        training.step_loss(m, batch, g(), training.TrainConfig(collision_weight=1.0))


@pytest.mark.parametrize("method", ["mpd-cl", "mpd-spline-cl"])
def test_mpd_variants_form_their_estimates_and_train_with_the_term(method, smoke_simple2d, monkeypatch):
    """MPD and MPD-Spline form x̂₀ as their samplers do; their -cl planners train through the shared
    loop with the collision term (weight 10), and plan."""
    from fsdbench.diffusion.training import load_checkpoint
    from fsdbench.planner import Problem

    home, _ = smoke_simple2d
    monkeypatch.setenv("FSDBENCH_HOME", str(home))
    cls = get_planner_class(method)
    assert cls.train_defaults == {"collision_weight": 10.0} and cls.table_block == "extension"
    path = cls.train("simple2d", profile="smoke", steps=4, progress=False)
    ck = load_checkpoint(path)
    assert ck["train_config"]["collision_weight"] == 10.0 and ck["step"] == 4
    from fsdbench.diffusion.training import load_model

    model = load_model(ck).train()
    env = get_env("simple2d")
    from fsdbench.data import dataset as ds

    data = ds.load(ds.find("simple2d", "smoke"))
    if method == "mpd-cl":
        x = torch.as_tensor(np.concatenate([data.at_resolution(64), np.zeros_like(data.at_resolution(64))], -1))
        batch = {"x0": model.normalize(x[:6]).float()}
    else:
        from planners.mpd_spline.bspline import fit_learnable

        learn, _ = fit_learnable(model.spline, data.at_resolution(64)[:6].astype(np.float64), data.start[:6],
                                 data.goal[:6])
        batch = {"cp0": model.norm_cp(torch.as_tensor(learn, dtype=torch.float32)),
                 "ctx": model.context_input(torch.as_tensor(data.start[:6], dtype=torch.float32),
                                            torch.as_tensor(data.goal[:6], dtype=torch.float32))}
    loss, est = model.loss(**batch, generator=torch.Generator().manual_seed(0), estimate=True)
    pos = est.positions(torch.ones(6, dtype=torch.bool))
    assert pos.shape == (6, 64, 2) and torch.isfinite(pos).all() and ((est.t >= 0) & (est.t < 1)).all()
    assert np.allclose(pos[:, 0].detach().numpy(), data.start[:6], atol=1e-5)
    out = cls(env).plan(Problem(env, "train", data.start[0], data.goal[0]), 2, 64)
    assert out.shape == (2, 64, 2)


def test_rollout_inputs_replace_only_the_low_noise_samples():
    """`collision_loss_rollout` rebuilds the inputs of samples with t < tmax from the model's own
    estimate: with no such sample the loss is the plain one, with all of them it differs; it
    refuses targets other than x0."""
    torch.manual_seed(0)
    b0, q = torch.randn(8, SMALL["modes"], 2) * 0.3, torch.rand(8, 2) * 2 - 1
    losses = {}
    for tmax in (0.0, 1.0):
        m = _model(collision_loss_rollout=0.2, collision_loss_tmax=tmax)
        plain = _model()
        plain.load_state_dict(m.state_dict())
        with torch.no_grad():
            losses[tmax] = [float(model.loss(b0, q, -q, generator=torch.Generator().manual_seed(0)))
                            for model in (m, plain)]
    assert losses[0.0][0] == pytest.approx(losses[0.0][1], abs=1e-7)
    assert abs(losses[1.0][0] - losses[1.0][1]) > 1e-4
    with pytest.raises(UserError, match="target x0"):
        FSDConfig(collision_loss_rollout=0.2, target="eps")


def test_compiled_training_step_matches_eager():
    """`compile_training` (torch.compile, on by default outside the smoke profile) changes how a
    training step's network evaluation runs, not what it computes: same loss and gradients as
    eager to float32 round-off (loss 1e-5 relative; gradients 1e-4 relative plus 1e-5 of the largest
    gradient), with the sine matrices embedded as constants."""
    torch.manual_seed(0)
    eager = _model().train()
    compiled = _model().train()
    compiled.load_state_dict(eager.state_dict())
    compiled.compile_training()
    b0, q = torch.randn(16, SMALL["modes"], 2) * 0.3, torch.rand(16, 2) * 2 - 1
    for step in range(2):  # the second call runs the cached compiled graph
        grads = []
        for m in (eager, compiled):
            m.zero_grad()
            loss = m.loss(b0, q, -q, generator=torch.Generator().manual_seed(step))
            loss.backward()
            grads.append((float(loss.detach()), [p.grad.clone() for p in m.parameters()]))
        (l_e, g_e), (l_c, g_c) = grads
        assert l_c == pytest.approx(l_e, rel=1e-5)
        scale = max(float(g.abs().max()) for g in g_e)  # some gradients are exactly 0 up to round-off
        for a, b in zip(g_e, g_c, strict=True):
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * scale)
    with torch.no_grad():  # no-grad calls (validation, sampling) take the eager path
        assert torch.equal(compiled.eval().predict(b0, torch.full((16,), 0.5), q, -q, 50)[0],
                           eager.eval().predict(b0, torch.full((16,), 0.5), q, -q, 50)[0])


def test_bf16_training_precision_changes_only_the_training_network_products():
    """`set_training_precision("bf16")` runs the network of gradient-taking training calls under
    bfloat16 autocast: the loss and gradients stay float32 and agree with float32 training to
    bfloat16 round-off (loss 2 % relative, the gradient direction cosine > 0.99); validation
    (eval) and no-grad calls are bit-identical to a float32 model's."""
    from fsdbench.diffusion.training import TrainConfig, native_bf16, prepare_model, resolve_precision

    torch.manual_seed(0)
    full, low = _model().train(), _model().train()
    low.load_state_dict(full.state_dict())
    low.set_training_precision("bf16")
    b0, q = torch.randn(64, SMALL["modes"], 2) * 0.3, torch.rand(64, 2) * 2 - 1
    out = []
    for m in (full, low):
        m.zero_grad()
        loss = m.loss(b0, q, -q, generator=torch.Generator().manual_seed(0))
        loss.backward()
        out.append((loss.detach(), torch.cat([p.grad.flatten() for p in m.parameters()])))
    (l_f, g_f), (l_b, g_b) = out
    assert l_b.dtype == torch.float32 and g_b.dtype == torch.float32
    assert float(l_b) == pytest.approx(float(l_f), rel=2e-2) and float(l_b) != float(l_f)
    assert float(torch.nn.functional.cosine_similarity(g_f, g_b, dim=0)) > 0.99
    t = torch.full((64,), 0.5)
    with torch.no_grad():
        assert torch.equal(low.predict(b0, t, q, -q, 50)[0], full.predict(b0, t, q, -q, 50)[0])
    assert torch.equal(low.eval().predict(b0, t, q, -q, 50)[0], full.eval().predict(b0, t, q, -q, 50)[0])
    # "auto" follows the CPU; a model that cannot lower its precision refuses an explicit bf16
    assert resolve_precision("auto", full) == ("bf16" if native_bf16() else "fp32")
    assert prepare_model(_model(), TrainConfig(compile=False, precision="fp32")) == "fp32"
    with pytest.raises(UserError, match="float32 only"):
        resolve_precision("bf16", torch.nn.Linear(2, 2))
    with pytest.raises(UserError, match="precision must be one of"):
        resolve_precision("fp16", full)


def test_a_failed_compile_falls_back_to_eager_with_a_warning(monkeypatch):
    """Where torch.compile cannot run (no C++ compiler), training goes on eager, saying so once."""
    def broken(fn, **kw):
        def call(*a, **k):
            raise RuntimeError("no C++ compiler found")
        return call

    m = _model().train()
    monkeypatch.setattr(torch, "compile", broken)
    m.compile_training()
    b0, q = torch.randn(4, SMALL["modes"], 2) * 0.3, torch.rand(4, 2) * 2 - 1
    with pytest.warns(UserWarning, match="training continues eager.*no C\\+\\+ compiler"):
        loss = m.loss(b0, q, -q, generator=torch.Generator().manual_seed(0))
    assert m._compiled_predict is None and torch.isfinite(loss)


def test_bad_model_settings():
    with pytest.raises(UserError):
        FSDConfig(alpha=0.5).prior()
    with pytest.raises(UserError):
        FunctionSpaceDiffusion(2, asdict(FSDConfig(modes=40)), [-1, -1], [1, 1], train_N=32)
    with pytest.raises(UserError):
        spectral.grid(2)


def test_model_rebuilds_from_init_args():
    """A checkpoint holds init_args + state_dict; the fixed Fourier-feature matrices (input and
    conditioning) are rebuilt from the config, so the rebuilt model predicts exactly what the
    original did."""
    torch.manual_seed(0)
    m = _model(fourier_features=8, cond_fourier=4)
    again = FunctionSpaceDiffusion(**m.init_args).eval()
    again.load_state_dict(m.state_dict())
    b, q = torch.randn(3, 8, 2), torch.rand(3, 2) * 2 - 1
    t = torch.full((3,), 0.3)
    with torch.no_grad():
        for x, y in zip(m.predict(b, t, q, -q, 64), again.predict(b, t, q, -q, 64), strict=True):
            assert torch.equal(x, y)


@pytest.mark.parametrize("basis", ["dst", "fft"])
@pytest.mark.parametrize("N", [3, 50, 64])
def test_operator_matches_the_layer_formula(basis, N):
    """The fused batch-major SpectralOperator equals the paper's layer written out directly:
    u ← σ(FiLM(W u + S⁻¹(R · S(u − line)) + line)) (DST) or σ(FiLM(W u + F⁻¹(R · F u))) (FFT)."""
    from fsdbench.nn.layers import endpoint_line

    torch.manual_seed(0)
    net = SpectralOperator(3, 2, cond_dim=5, width=8, layers=3, modes=6, projection=16, basis=basis).double()
    for film in net.films:  # non-trivial conditioning (FiLM starts as the identity)
        torch.nn.init.normal_(film.net[-1].weight, std=0.3)
    x, tau, cond = torch.randn(4, N, 3, dtype=torch.float64), spectral.grid(N, torch.float64), torch.randn(4, 5,
                                                                                                           dtype=torch.float64)

    def spec_ref(conv, u):
        if basis == "dst":
            K = min(conv.modes, N - 2)
            line = endpoint_line(u, tau)
            b = torch.einsum("bkc,kcd->bkd", spectral.dst_coeffs(u - line, K), conv.weight[:K])
            return spectral.dst_synth(b, N) + line
        K = min(conv.modes, N // 2 + 1)
        f = torch.fft.rfft(u, dim=1, norm="forward")[:, :K]
        out = torch.zeros(u.shape[0], N // 2 + 1, u.shape[2], dtype=f.dtype)
        out[:, :K] = torch.einsum("bkc,kcd->bkd", f, conv.weight[:K].to(f.dtype))
        return torch.fft.irfft(out, n=N, dim=1, norm="forward")

    with torch.no_grad():
        u = net.lift(torch.cat([x, tau[None, :, None].expand(4, -1, 1)], dim=-1))
        for i, (spec, w, film) in enumerate(zip(net.spectral, net.pointwise, net.films, strict=True)):
            v = film(w(u) + spec_ref(spec, u), cond)
            u = v if i == len(net.spectral) - 1 else net.act(v)
        torch.testing.assert_close(net(x, tau, cond), net.project(u), rtol=1e-10, atol=1e-10)


def test_clearance_features_are_the_training_obstacles_distance():
    """The clearance inputs are tanh(d/s) of the distance from each point of the absolute noisy
    trajectory to the training obstacles (minus the robot radius), and survive a rebuild from
    init_args."""
    from planners.fsdmp import training_obstacles

    env = get_env("dense2d")
    cfg = asdict(FSDConfig(modes=8, width=16, layers=2, fourier_features=0, pos_features=0,
                           clearance_scales=(0.05, 0.2)))
    m = FunctionSpaceDiffusion(2, cfg, [-1, -1], [1, 1], train_N=64, obstacles=training_obstacles(env))
    again = FunctionSpaceDiffusion(**m.init_args)
    b, q = torch.randn(3, 8, 2) * 0.1, torch.rand(3, 2) * 1.6 - 0.8
    tau = spectral.grid(64)
    feats = again.net_input(b, q, -q, tau)
    x = spectral.from_zero_end(spectral.dst_synth(b, 64), q, -q, tau).double()
    d = env.obstacles("train").sdf(x) - env.robot.sphere_radii[0]
    for j, s in enumerate((0.05, 0.2)):
        np.testing.assert_allclose(feats[..., 4 + j].numpy(), torch.tanh(d / s).numpy(), atol=1e-5)
    # a point-mass model saved before the Panda had clearance features: no robot, a `robot_radius`
    older = FunctionSpaceDiffusion(2, cfg, [-1, -1], [1, 1], train_N=64,
                                   obstacles={**training_obstacles(env), "robot_radius": 0.01})
    torch.testing.assert_close(older.net_input(b, q, -q, tau), feats)


def test_panda_clearance_features_are_each_sphere_distance():
    """On the Panda there is one clearance channel per collision sphere and scale: tanh(d/s) of the
    sphere's signed distance to the training obstacles, its centre from forward kinematics."""
    from fsdbench.geometry.robots import Panda
    from planners.fsdmp import training_obstacles

    env = get_env("spheres3d")
    lo, hi = env.robot.q_lower.tolist(), env.robot.q_upper.tolist()
    cfg = asdict(FSDConfig(modes=8, width=16, layers=2, fourier_features=0, pos_features=0,
                           clearance_scales=(0.05, 0.2)))
    m = FunctionSpaceDiffusion(7, cfg, lo, hi, train_N=16, obstacles=training_obstacles(env), robot="panda")
    again = FunctionSpaceDiffusion(**m.init_args)
    q_s, q_g = torch.zeros(2, 7), torch.full((2, 7), 0.4)
    q_s[:, 3] = q_g[:, 3] = -1.5
    b, tau = torch.randn(2, 8, 7) * 0.05, spectral.grid(16)
    feats = again.net_input(b, q_s, q_g, tau)
    x = spectral.from_zero_end(spectral.dst_synth(b, 16), q_s, q_g, tau).double()
    d = env.obstacles("train").sdf(Panda().spheres(x)) - torch.as_tensor(Panda.sphere_radii)
    n = len(Panda.sphere_radii)
    assert feats.shape[-1] == 2 * 7 + 2 * n
    for j, s in enumerate((0.05, 0.2)):
        np.testing.assert_allclose(feats[..., 14 + j * n:14 + (j + 1) * n].numpy(), torch.tanh(d / s).numpy(),
                                   atol=1e-4)


def test_kinematic_conditioning_is_the_link_frames_of_the_endpoints():
    """cond_kinematics appends the Panda's link-frame positions at q_s and q_g (pytorch-kinematics)
    to the conditioning vector, survives a rebuild from init_args, and is refused for the point mass."""
    from fsdbench.geometry.robots import Panda

    env = get_env("warehouse")
    cfg = asdict(FSDConfig(**SMALL, cond_kinematics=True))
    lo, hi = env.robot.q_lower.tolist(), env.robot.q_upper.tolist()
    m = FunctionSpaceDiffusion(7, cfg, lo, hi, robot="panda")
    again = FunctionSpaceDiffusion(**m.init_args)
    again.load_state_dict(m.state_dict())
    q_s, q_g = torch.zeros(2, 7), torch.full((2, 7), 0.3)
    q_s[:, 3] = q_g[:, 3] = -1.5
    cond = again.condition(q_s, q_g, torch.rand(2))
    frames = Panda().frame_matrices(q_g.double())[..., :3, 3].flatten(-2)
    start = 14 + frames.shape[-1]  # after the normalised q_s, q_g and q_s's frames
    np.testing.assert_allclose(cond[:, start:start + frames.shape[-1]].numpy(), frames.numpy(), atol=1e-5)
    b = torch.randn(2, SMALL["modes"], 7) * 0.1
    t = torch.rand(2)
    torch.testing.assert_close(again.predict(b, t, q_s, q_g, 64), m.predict(b, t, q_s, q_g, 64))
    with pytest.raises(UserError, match="link frames"):
        FunctionSpaceDiffusion(2, asdict(FSDConfig(**SMALL, cond_kinematics=True)), [-1, -1], [1, 1],
                               robot="pointmass")
    with pytest.raises(UserError, match="robot"):
        FunctionSpaceDiffusion(7, cfg, lo, hi)


def test_model_defaults_per_robot_under_every_variant():
    """The Panda defaults to v from the paper's inputs, the point mass to x0 with the features; each
    ablation variant keeps the robot's defaults and swaps only its own part; --set wins over both."""
    for name, swapped in (("fsdmp", {}), ("fsdmp-fno", {"basis": "fft"}), ("fsdmp-white", {"white": True}),
                          ("fsdmp-unet", {"backbone": "unet"})):
        cls = get_planner_class(name)
        panda, point = cls.model_config("panda"), cls.model_config("pointmass")
        assert (panda.target, panda.pos_features, panda.fourier_features) == ("v", 0, 0)
        assert point == replace(FSDConfig(), **swapped)
        assert panda == replace(FSDConfig(), target="v", pos_features=0, fourier_features=0, **swapped)
        assert cls.model_config("panda", target="x0").target == "x0"


def test_fsdmp_trains_the_papers_objective_everywhere_and_fsdmp_cl_adds_the_collision_term():
    """`fsdmp` and its Table II variants never add a term to the paper's loss, in any environment or
    profile; `fsdmp-cl` always does, with its validation-chosen recipe on the point mass; no cpu
    recipe pins its steps or data (the environment's budget and dataset are every planner's); every
    recipe names its decision entry; --set wins over a recipe."""
    from fsdbench.config import PROFILES
    from fsdbench.diffusion.training import TrainConfig
    from fsdbench.registry import env_names
    from planners.fsdmp import recipes

    for name in ("fsdmp", "fsdmp-fno", "fsdmp-white", "fsdmp-unet"):
        cls = get_planner_class(name)
        for env_name in env_names():
            robot = get_env(env_name).robot_name
            for profile in PROFILES:
                cfg = cls.model_config(robot, env_name, profile)
                assert cfg.collision_loss == 0.0 and cfg.collision_loss_rollout == 0.0, (name, env_name, profile)
    fsdmp, cl = get_planner_class("fsdmp"), get_planner_class("fsdmp-cl")
    assert fsdmp.model_config("pointmass", "simple2d", "cpu") == FSDConfig()
    assert cl.model_config("pointmass", "simple2d", "cpu") == replace(
        FSDConfig(), collision_loss=10.0, collision_loss_tmax=0.6, fourier_features=64)
    assert cl.model_config("pointmass", "dense2d", "cpu") == replace(
        FSDConfig(), collision_loss=10.0, collision_loss_rollout=0.2, width=128)
    assert cl.model_config("panda", "warehouse", "cpu") == replace(fsdmp.model_config("panda"), collision_loss=10.0)
    assert cl.model_config("pointmass", "simple2d", "smoke").collision_loss == 10.0
    for name in ("fsdmp", "fsdmp-cl", "fsdmp-fno", "fsdmp-white", "fsdmp-unet"):
        for e in env_names():
            recipe = get_planner_class(name).recipe(e, "cpu")
            assert recipe.steps is None and recipe.contexts is None, (name, e)
    assert get_planner_class("fsdmp-unet").model_config("panda", "warehouse", "cpu") == replace(
        fsdmp.model_config("panda"), backbone="unet")
    assert fsdmp.recipe("simple2d", "smoke") == recipes.Recipe() and TrainConfig.for_profile("cpu").steps == 20_000
    assert cl.model_config("pointmass", "simple2d", "cpu", collision_loss=0.0, fourier_features=128,
                           collision_loss_tmax=0.3) == FSDConfig()
    entries = (Path(__file__).parents[1] / "docs" / "decisions.md").read_text()
    for recipe in (r for by_profile in recipes.RECIPES.values() for by_env in by_profile.values()
                   for r in by_env.values()):
        assert recipe.reason and f"## {recipe.decision}:" in entries, recipe
    for default in (*recipes.SAMPLER.values(), *recipes.ROBOT_MODEL.values(), *recipes.AUGMENTATION.values(),
                    *recipes.GUIDANCE.values()):
        assert default.reason and f"## {default.decision}:" in entries, default
    # the recipes' collision settings become the training loop's term; fsdmp has none
    assert fsdmp.collision_settings(cl.model_config("pointmass", "simple2d", "cpu")) == {
        "collision_weight": 10.0, "collision_margin": 0.02, "collision_tmax": 0.6}
    assert fsdmp.collision_settings(FSDConfig()) == {}
    # every point-mass cpu dataset has the reference's 500 contexts, one content key
    from fsdbench.config import DatasetConfig
    from fsdbench.data import dataset as ds

    dense = get_env("dense2d")
    assert dense.dataset_config("cpu").contexts == 500
    assert dense.dataset_config("cpu", contexts=300, per_context=None).contexts == 300
    assert dense.dataset_config("paper").contexts == 500 and get_env("simple2d").dataset_config("cpu").contexts == 500
    assert ds.config_key(dense.dataset_config("cpu")) == ds.config_key(DatasetConfig.for_env("cpu", "pointmass"))


def test_unet_ablation_has_a_comparable_parameter_count():
    """The paper's UNet ablation swaps the backbone at a comparable size (within 20 % here)."""
    n = {}
    for backbone in ("operator", "unet"):
        m = FunctionSpaceDiffusion(2, asdict(FSDConfig(backbone=backbone)), [-1, -1], [1, 1])
        n[backbone] = sum(p.numel() for p in m.parameters())
    assert 0.8 < n["unet"] / n["operator"] < 1.2, n


def test_noise_scale_is_a_temperature_from_unbiased_to_deterministic():
    """noise_scale 1 is the default sampler; 0 removes the fresh noise, so the chain is deterministic
    given its start and, from pure noise at t = 1 (where x̂₀ all but ignores its input, ᾱ being
    clamped just above 0), the samples are alike to within 1 % of the default sampler's spread."""
    model = _model()
    q_s, q_g = torch.tensor([[-0.5, -0.5]] * 4), torch.tensor([[0.5, 0.5]] * 4)

    def sample(**kw):
        return ddim_sample(model, q_s, q_g, 64, steps=6, eta=1.0, generator=torch.Generator().manual_seed(3), **kw)

    assert torch.equal(sample(), sample(noise_scale=1.0))
    cold = sample(noise_scale=0.0)
    spread = lambda x: float((x - x.mean(0)).abs().max())  # noqa: E731
    assert spread(cold) < 1e-2 * spread(sample())
    # the option leaves the settings id of the default sampler (and so the stored rows) untouched
    planner = get_planner_class("fsdmp")
    env = get_env("simple2d")
    assert "noise_scale" not in planner(env).settings(False)
    assert planner(env, noise_scale=0.5).settings_id(False) != planner(env).settings_id(False)


def test_clamp_x0_keeps_samples_near_the_data_range_and_shares_fsdmp_models():
    """clamp_x0 (MPD's x̂₀ regulariser): an untrained, wide model's samples leave the training data's
    per-joint range by far; clamped, they stay within the K-mode projection's ripple of it. A model
    without a recorded range says so; fsdmp-clamp loads fsdmp's models and trains none of its own."""
    box = [[-0.5, -0.1], [0.5, 0.25]]  # the range is the endpoints' box: every excursion leaves it
    model = FunctionSpaceDiffusion(2, asdict(FSDConfig(**SMALL)), [-1.0, -1.0], [1.0, 1.0], scale=[20.0, 20.0],
                                   data_range=box).eval()
    assert torch.equal(FunctionSpaceDiffusion(**model.init_args).data_range, model.data_range)
    q_s, q_g = torch.tensor([box[0]] * 8), torch.tensor([box[1]] * 8)
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    free = ddim_sample(model, q_s, q_g, 64, steps=6, generator=gen())
    held = ddim_sample(model, q_s, q_g, 64, steps=6, generator=gen(), clamp_x0=True)
    lo, hi = torch.tensor(box)
    outside = lambda x: float(torch.clamp(torch.maximum(lo - x, x - hi), min=0).max())  # noqa: E731
    assert outside(free) > 0.3
    assert outside(held) < 0.25 * outside(free)
    with pytest.raises(UserError, match="no training-data range"):
        ddim_sample(_model(), q_s, q_g, 64, steps=2, clamp_x0=True)
    clamp = get_planner_class("fsdmp-clamp")
    assert clamp.model_name() == "fsdmp" and get_planner_class("fsdmp").model_name() == "fsdmp"
    env = get_env("simple2d")
    assert clamp(env).checkpoint_path == get_planner_class("fsdmp")(env).checkpoint_path
    assert clamp(env).settings_id(False) != get_planner_class("fsdmp")(env).settings_id(False)
    assert "clamp_x0" not in get_planner_class("fsdmp")(env).settings(False)


def test_distilled_data_are_valid_guided_samples_and_train_their_own_model(smoke_simple2d, tmp_path, monkeypatch):
    """`fsdbench distill`: every kept path passes the validity checker and ends exactly at its pair;
    with detours_only every pair's straight line is blocked; a block redrawn after its file is lost
    is the same; training with the extra data merges both datasets into a model of its own tag, and
    `training_split` rebuilds the merged data. A non-distilled directory is refused."""
    import shutil

    from fsdbench.cli import _distilled_path
    from fsdbench.data import distill
    from fsdbench.data.dataset import context_path
    from fsdbench.data.storage import load_arrays
    from fsdbench.diffusion.checkpoint import load_checkpoint
    from fsdbench.geometry.validity import ValidityChecker
    from fsdbench.registry import make_planner

    home, expert_root = smoke_simple2d
    shutil.copytree(home / "datasets", tmp_path / "datasets")
    monkeypatch.setenv("FSDBENCH_HOME", str(tmp_path))
    cls = get_planner_class("fsdmp")
    cls.train("simple2d", profile="smoke", steps=2, progress=False, **SMALL)
    env = get_env("simple2d")
    checker = ValidityChecker(env, "train")
    cfg = distill.DistillConfig(queries=5, samples=6, per_query=2, detours_only=True, batch=4)
    root = distill.build("simple2d", "fsdmp", cfg, progress=False)
    data = distill.load(root)
    assert len(data.contexts) == 5 and len(data.trajs) > 0 and all(c["kept"] <= 2 for c in data.contexts)
    assert checker.check(torch.as_tensor(data.trajs)).valid.all()
    np.testing.assert_array_equal(data.trajs[:, 0], data.start.astype(np.float32))
    np.testing.assert_array_equal(data.trajs[:, -1], data.goal.astype(np.float32))
    firsts = np.unique(data.context, return_index=True)[1]
    assert not any(distill.straight_line_valid(checker, data.start[i], data.goal[i]) for i in firsts)
    before = load_arrays(context_path(root, 1))[0]
    context_path(root, 1).unlink()
    distill.build("simple2d", "fsdmp", cfg, progress=False)
    after = load_arrays(context_path(root, 1))[0]
    assert all(np.array_equal(before[k], after[k]) for k in before)

    path = cls.train("simple2d", profile="smoke", steps=2, progress=False, extra_data=root, **SMALL)
    assert path.parent.name == "simple2d-distilled-" + root.name.rsplit("-", 1)[-1] + "-5pairs"
    ck = load_checkpoint(path)
    expert_id, extra_id = ck["dataset_id"].split("+")
    assert extra_id == data.id and ck["extra_data_dir"] == str(root)
    student = make_planner("fsdmp@" + path.parent.name.removeprefix("simple2d-"), env)
    merged, held_out = student.training_split()
    assert len(merged.trajs) == len(held_out) == len(data.trajs) + int(expert_id.split(":")[2].removesuffix("traj"))
    assert len(np.unique(merged.context)) == len(merged.contexts)
    # growing the set (same directory, more pairs) leaves the trained run's split alone and trains
    # a model of its own
    grown = distill.build("simple2d", "fsdmp", replace(cfg, queries=7), progress=False)
    assert grown == root and len(distill.load(root).contexts) == 7
    assert len(student.training_split()[0].trajs) == len(merged.trajs)
    path7 = cls.train("simple2d", profile="smoke", steps=2, progress=False, extra_data=root, **SMALL)
    assert path7.parent.name == path.parent.name.replace("-5pairs", "-7pairs")
    with pytest.raises(UserError, match="not a distilled dataset"):
        distill.load(expert_root)
    with pytest.raises(UserError, match="no such distilled dataset.*found: simple2d-fsdmp"):
        _distilled_path("nope")


def test_a_resume_under_another_step_count_says_its_schedule_changes(tmp_path):
    """Re-running with a larger --steps continues the checkpoint (how a budget is raised), and says
    that the cosine schedule is now the new step count's."""
    import io

    from rich.console import Console

    from fsdbench.diffusion import training

    g = torch.Generator().manual_seed(0)
    data = {"b0": torch.randn(32, 8, 2, generator=g) * 0.3, "q_s": torch.rand(32, 2, generator=g) - 0.5,
            "q_g": torch.rand(32, 2, generator=g) - 0.5}
    cfg = training.TrainConfig(steps=4, batch_size=8, warmup=1, ema_warmup=1, val_every=2, checkpoint_every=2,
                               compile=False)
    meta = {"dataset_id": "synthetic"}
    training.train(_model(), data, data, cfg, tmp_path, meta, progress=False)
    out = io.StringIO()
    training.train(_model(), data, data, replace(cfg, steps=6), tmp_path, meta,
                   console=Console(file=out, width=400), progress=False)
    text = out.getvalue()
    assert "trained to step 4 of a 4-step schedule" in text and "6-step schedule" in text
    assert training.load_checkpoint(tmp_path / "last.pt")["step"] == 6


def test_training_counts_its_flops_and_a_tflop_budget_sets_the_steps(tmp_path):
    """The loop counts one step's forward + backward FLOPs (FlopCounterMode) and records them, the
    host CPU and the cumulated FLOPs in the checkpoint and the log; `budget_tflop` turns a budget into
    steps; `keep_every` keeps the checkpoints along the way."""
    import json

    from fsdbench.diffusion import training

    g = torch.Generator().manual_seed(0)
    data = {"b0": torch.randn(32, 8, 2, generator=g) * 0.3, "q_s": torch.rand(32, 2, generator=g) - 0.5,
            "q_g": torch.rand(32, 2, generator=g) - 0.5}
    model = _model()
    idx = torch.randint(0, 32, (8,), generator=torch.Generator().manual_seed(0))
    per_step = training.step_flops(model, training._batch(data, idx))
    assert per_step > 0
    cfg = training.TrainConfig(batch_size=8, warmup=1, ema_warmup=1, val_every=2, checkpoint_every=100,
                               budget_tflop=5.5 * per_step / 1e12, keep_every=2, compile=False)
    training.train(_model(), data, data, cfg, tmp_path, {"dataset_id": "synthetic"}, progress=False)
    ck = training.load_checkpoint(tmp_path / "last.pt")
    assert ck["step"] == ck["train_config"]["steps"] == 6  # ceil(5.5)
    assert ck["flops_per_step"] == per_step and ck["train_flops"] == 6 * per_step and ck["host_cpu"]
    assert sorted(p.name for p in tmp_path.glob("step-*.pt")) == ["step-2.pt", "step-4.pt", "step-6.pt"]
    assert training.load_checkpoint(tmp_path / "step-4.pt")["step"] == 4
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["flops"] for r in log] == [2 * per_step, 4 * per_step, 6 * per_step]
    with pytest.raises(UserError, match="--budget-tflop must be positive"):
        training.steps_for_budget(0.0, per_step)
