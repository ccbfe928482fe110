"""Training compute: the FLOP counter against analytic counts, one TFLOP budget across planners,
and the compute figure's curves."""

from dataclasses import asdict

import pytest
import torch
from torch import nn

from fsdbench.diffusion import training
from fsdbench.diffusion.function_space import FSDConfig, FunctionSpaceDiffusion


def _fsdmp(**kw) -> FunctionSpaceDiffusion:
    cfg = FSDConfig(**{**dict(modes=16, width=32, layers=2, projection=64, time_embed=16,
                              pos_features=0, fourier_features=0), **kw})
    return FunctionSpaceDiffusion(2, asdict(cfg), [-1.0, -1.0], [1.0, 1.0], train_N=64)


def _fsdmp_batch(model: FunctionSpaceDiffusion, B: int) -> dict:
    g = torch.Generator().manual_seed(0)
    return {"b0": torch.randn(B, model.cfg.modes, 2, generator=g) * 0.3,
            "q_s": torch.rand(B, 2, generator=g) - 0.5, "q_g": torch.rand(B, 2, generator=g) - 0.5}


def _mpd(base: int = 8):
    from planners.mpd import MPDDiffusion

    return MPDDiffusion(2, 64, (1, 2, 4), base=base)


def _mpd_batch(B: int) -> dict:
    return {"x0": torch.rand((B, 64, 4), generator=torch.Generator().manual_seed(0)) * 2 - 1}


def test_one_fsdmp_step_counts_the_flops_of_its_gemms():
    """Forward: the lift, per layer the analysis [K+2, N] GEMM, the per-mode c×c mixing, the synthesis,
    the pointwise c×c product and the FiLM MLP, then the projection, the input synthesis and the output
    analysis. Backward: a product with a parameter and a gradient-carrying input costs 2× its forward
    (both gradients), one with a constant operand (the sine matrices, the data-fed lift and FiLM
    input layers) 1×."""
    model = _fsdmp()
    B, N, C = 16, 64, 2
    net = model.net
    c, K, P, out = net.lift.out_features, min(model.cfg.modes, N - 2), net.project[0].out_features, C
    inputs, d = net.lift.in_features - 1, net.films[0].net[0].in_features
    h = net.films[0].net[0].out_features
    lift = 2 * B * N * inputs * c
    per_layer = {"analysis": 2 * B * (K + 2) * N * c, "mixing": 2 * K * B * c * c,
                 "synthesis": 2 * B * N * (K + 2) * c, "pointwise": 2 * B * N * c * c,
                 "film_in": 2 * B * d * h, "film_out": 2 * B * h * 2 * c}
    project = 2 * B * N * (c * P + P * out)
    input_synth, output_analysis = 2 * B * N * K * C, 2 * B * K * N * out
    layers = len(net.spectral)
    forward = lift + layers * sum(per_layer.values()) + project + input_synth + output_analysis
    backward = (lift + layers * (per_layer["analysis"] + 2 * per_layer["mixing"] + per_layer["synthesis"]
                                            + 2 * per_layer["pointwise"] + per_layer["film_in"]
                                            + 2 * per_layer["film_out"])
                + 2 * project + output_analysis)
    counted = training.step_flops(model.train(), _fsdmp_batch(model, B))
    assert counted == pytest.approx(forward + backward, rel=0.10)


def test_one_mpd_step_counts_the_flops_of_its_convolutions():
    """Every Conv1d, ConvTranspose1d and Linear of the U-Net, from the shapes a forward pass sees:
    2·(output elements)·(inputs per output) forward, and the same again for each gradient taken (the
    weights always, the input where it carries one)."""
    model = _mpd().train()
    batch = _mpd_batch(16)
    analytic = []

    def count(module, args, out):
        x = args[0]
        if isinstance(module, nn.Linear):
            fwd = 2 * out.numel() * module.in_features
        elif isinstance(module, nn.ConvTranspose1d):
            fwd = 2 * x.numel() * module.out_channels * module.kernel_size[0]
        else:
            fwd = 2 * out.numel() * module.in_channels // module.groups * module.kernel_size[0]
        analytic.append(fwd * (3 if x.requires_grad else 2))

    hooks = [m.register_forward_hook(count) for m in model.modules()
             if isinstance(m, nn.Conv1d | nn.ConvTranspose1d | nn.Linear)]
    counted = training.step_flops(model, batch)
    for hk in hooks:
        hk.remove()
    assert len(analytic) > 20  # every layer of the U-Net was seen
    assert counted == pytest.approx(sum(analytic), rel=0.10)


def test_two_planners_given_one_tflop_budget_train_for_flops_within_5_percent(tmp_path):
    """An FSD-MP and an MPD model, one budget: each trains ceil(budget / its FLOPs per step) steps,
    and the FLOPs recorded in their checkpoints agree within 5 %."""
    fsd, mpd = _fsdmp(width=64), _mpd()  # about 56 MFLOP a step each at batch 8
    fsd_batch, mpd_batch = _fsdmp_batch(fsd, 8), _mpd_batch(8)
    per_step = {"fsdmp": training.step_flops(fsd, fsd_batch), "mpd": training.step_flops(mpd, mpd_batch)}
    budget = 25 * max(per_step.values()) / 1e12  # at least 25 steps each, so one step is under 5 %
    flops = {}
    for name, model, data in (("fsdmp", fsd, fsd_batch), ("mpd", mpd, mpd_batch)):
        cfg = training.TrainConfig(batch_size=8, warmup=1, ema_warmup=1, val_every=1000, checkpoint_every=1000,
                                   budget_tflop=budget, compile=False)
        training.train(model, data, data, cfg, tmp_path / name, {"dataset_id": "synthetic"}, progress=False)
        ck = training.load_checkpoint(tmp_path / name / "last.pt")
        assert ck["step"] == -(-int(budget * 1e12) // per_step[name])
        flops[name] = ck["train_flops"]
    assert flops["fsdmp"] == pytest.approx(flops["mpd"], rel=0.05)
    assert min(flops.values()) >= budget * 1e12 * (1 - 1e-9)


def test_compute_curve_reads_the_hook_records_of_a_training_log():
    from fsdbench.evaluation.plots import compute_curve, compute_figure

    log = [{"step": 500, "val_loss": 0.2, "train_seconds": 60.0, "flops": 5e12},
           {"step": 1000, "train_seconds": 120.0, "flops": 1e13, "val_valid_N64": 0.25, "val_valid_N1024": 0.2},
           {"step": 2000, "train_seconds": 240.0, "flops": 2e13, "val_valid_N64": 0.5}]
    assert compute_curve(log) == [(10.0, 2.0, 25.0), (20.0, 4.0, 50.0)]
    assert compute_curve(log, N=1024) == [(10.0, 2.0, 20.0)]
    fig = compute_figure({"mpd": compute_curve(log), "mpd-cl": compute_curve(log)}, {"gpmp": 40.0}, "t")
    styles = [line.get_linestyle() for line in fig.axes[0].lines]
    assert styles[:2] == ["-", "--"] and len(fig.axes[0].lines) == 3


def test_every_learned_planner_trains_the_environments_budget_unless_told_its_steps(smoke_simple2d, monkeypatch):
    """Without --steps, FSD-MP, MPD and MPD-Spline train `Environment.train_budget_tflop` of the
    profile: the FLOPs in their checkpoints agree within 5 %; --steps still sets the steps."""
    from fsdbench.registry import get_env, get_planner_class

    home, _ = smoke_simple2d
    monkeypatch.setenv("FSDBENCH_HOME", str(home))
    budget = 0.07  # TFLOP: 20 smoke steps of MPD, the costliest step of the three
    monkeypatch.setitem(get_env("simple2d").train_budget_tflop, "smoke", budget)
    flops = {}
    for name in ("fsdmp", "mpd", "mpd-spline"):
        path = get_planner_class(name).train("simple2d", profile="smoke", progress=False, tag="budget")
        ck = training.load_checkpoint(path)
        assert ck["train_config"]["budget_tflop"] == budget and ck["step"] >= 20, name
        flops[name] = ck["train_flops"]
    assert max(flops.values()) <= 1.05 * min(flops.values()) and min(flops.values()) >= budget * 1e12
    path = get_planner_class("mpd").train("simple2d", profile="smoke", steps=2, progress=False, tag="steps")
    assert training.load_checkpoint(path)["step"] == 2
