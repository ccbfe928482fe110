"""Function-space diffusion (FSD-MP, paper §IV; Algorithms 1-2) over zero-end trajectories.

The diffusion state is the vector of the first K sine coefficients b of x̃ = x − (1−τ)q_s − τq_g
(channel-normalised). It does not depend on N: the network sees x̃_t synthesised on whatever grid
is asked for, and its output is analysed back to K coefficients. Consequences, by design:
- endpoints are exact at every N (the synthesis has zero ends; the affine term restores q_s, q_g);
- samples are band-limited to K modes, so the high-mode amplification of ε-prediction with a
  fast-decaying spectrum (function-space-notes §5.1) cannot occur — modes above K carry neither
  noise nor signal, and the network output's modes above K are discarded by the analysis.

Targets (`target`): "x0" (predict x̃₀), "v" (per mode v = √α ε − √(1−α) x₀ with ε the whitened
noise, i.e. x̂₀ = √α b_t/s_ξ... see `predict`), "eps" (the paper's ξ-MSE), "eps_white" (ξ whitened
per mode). Every target yields x̂₀ and ξ̂ for the mode-wise DDIM step. The defaults were chosen on
validation queries (docs/decisions.md: fsdmp-pointmass-target, fsdmp-panda-target).

Network input: the noisy residual x̃_t, the straight line (1−τ)q_s + τq_g (so the network sees the
absolute trajectory x̃_t + line, which is what obstacles depend on) and τ, all pointwise in τ.
"""

from __future__ import annotations

import warnings
from contextlib import nullcontext
from dataclasses import asdict, dataclass

import torch
from torch import nn

from fsdbench import spectral
from fsdbench.device import rand, randn
from fsdbench.diffusion.normalize import to_unit
from fsdbench.diffusion.schedules import cosine_alpha_bar, timestep_embedding
from fsdbench.errors import UserError
from fsdbench.nn.layers import endpoint_line

TARGETS = ("x0", "v", "eps", "eps_white")


@dataclass(frozen=True)
class FSDConfig:
    # the paper's network: K modes, a DST-FNO of this width and depth (docs/decisions.md: fsdmp-network)
    modes: int = 32  # K
    width: int = 64
    layers: int = 4
    projection: int = 128
    time_embed: int = 64
    basis: str = "dst"  # "dst" (FSD-MP) | "fft" (FNO ablation)
    backbone: str = "operator"  # "operator" | "unet" (UNet ablation)
    # the U-Net's base channels: 24 gives 615k parameters against the DST-FNO's 669k (point mass),
    # the paper's "comparable parameter count" (32 would give 1.05M, `width` = 64 gave 4.0M)
    unet_base: int = 24
    # Matérn noise C = σ²(−Δ + κ²)^(−α), σ² normalised so c_1 = 1; white=True is the ablation.
    # α = 1 from a sweep 0.6–2 on validation queries (docs/decisions.md: fsdmp-matern-alpha)
    alpha: float = 1.0
    kappa: float = 3.14159
    white: bool = False
    drift: str = "constant"  # λ_k ≡ 1 (standard VP per mode) or "power"
    gamma: float = 0.0
    target: str = "x0"  # the point mass's; the Panda's is "v" (docs/decisions.md: fsdmp-pointmass-target)
    # sin/cos(2^j π x) of the absolute noisy trajectory (normalised to [-1, 1] by the joint limits),
    # j < pos_features: pointwise in τ, so resolution-free; lets the operator represent the fixed
    # obstacle layout as a function of position (docs/decisions.md: fsdmp-input-features)
    pos_features: int = 4
    # random Fourier features sin/cos(2π B x) of the whole normalised configuration (B ~ N(0, σ²),
    # fixed by a seed, saved with the model): joint in all coordinates, so one feature can pick out a
    # region of C-space (an obstacle) without the network having to build products of octaves
    # (docs/decisions.md: fsdmp-input-features)
    fourier_features: int = 128
    fourier_scale: float = 2.0
    # clearance features: for each collision sphere of the robot at each point of the absolute noisy
    # trajectory, the signed distance of the sphere to the training obstacles, as tanh(d/s) for s in
    # `clearance_scales` (one channel per sphere and scale: 1 for the point mass, 44 for the Panda,
    # whose sphere centres come from forward kinematics). Still a pointwise function of the
    # configuration, like the Fourier features, but one the network does not have to learn. The
    # obstacles travel in the model's init arguments. Off = the paper's inputs: no gain on
    # validation queries (docs/decisions.md: fsdmp-clearance-features).
    clearance_scales: tuple[float, ...] = ()
    # random Fourier features sin/cos(2π B_c [q_s; q_g]) appended to the FiLM conditioning vector.
    # The pointwise path sees its position through Fourier features, but the conditioning MLP sees
    # plain endpoint coordinates, a smooth function of which cannot switch routes sharply (which
    # side of an obstacle) between nearby start–goal pairs. 0 = the paper's plain [q_s; q_g; emb(t)].
    # Off: it over-fits the training pairs on simple2d (docs/decisions.md: fsdmp-cond-fourier).
    cond_fourier: int = 0
    cond_fourier_scale: float = 1.0
    # the robot's link-frame positions at q_s and q_g (forward kinematics; metres, world frame)
    # appended to the FiLM conditioning vector. Which route a Panda path takes depends on where the
    # arm starts and ends in the workspace (which shelf, which side of a post), a function of the
    # joint angles that a few hundred training contexts do not teach the conditioning MLP. Needs a
    # robot with frames (`robot` init argument); a fixed encoding (no gradient). Off = the paper's
    # plain [q_s; q_g; emb(t)]: no gain on warehouse (docs/decisions.md: fsdmp-cond-kinematics).
    cond_kinematics: bool = False
    # The collision term of the training loss as the recipes declare it: the training loop computes
    # it (TrainConfig.collision_weight / _margin / _tmax, which FSDMPPlanner.train sets from these
    # three; `X0Estimate` carries x̂₀ on the training grid). It teaches the network where the
    # obstacles are directly, not only through the paths that avoid them. 0 = the paper's loss:
    # FSD-MP stays the paper's method; `fsdmp-cl` trains with weight 10
    # (docs/decisions.md: fsdmp-cl-weight). Kept in the init arguments for provenance.
    collision_loss: float = 0.0
    collision_loss_margin: float = 0.02
    collision_loss_tmax: float = 0.3
    # exposure bias: in sampling, the input at low t is the model's own earlier estimate re-noised
    # (η = 1), which may cut through an obstacle, where training only ever shows data paths noised.
    # With a span d > 0, each sample with t < `collision_loss_tmax` gets that input instead:
    # x̂₀' = model(b_{t'}) at t' = t + U(0, d) (no gradient), then b_t = √α(t) x̂₀' + √(1−α(t)) ξ.
    # Its targets stay the data path (x₀ loss) and a collision-free x̂₀ (the collision term).
    # One extra forward pass on that part of the batch. 0 = off. Target `x0` only
    # (docs/decisions.md: fsdmp-cl-dense2d).
    collision_loss_rollout: float = 0.0

    def __post_init__(self):
        if self.target not in TARGETS:
            raise UserError(f"unknown target '{self.target}'; valid: {', '.join(TARGETS)}")
        if self.basis not in ("dst", "fft"):
            raise UserError(f"unknown basis '{self.basis}'; valid: dst, fft")
        if self.collision_loss_rollout and self.target != "x0":
            raise UserError(f"collision_loss_rollout needs target x0 (got '{self.target}'): the rollout "
                            "input has a data target x₀ but no consistent noise target")

    @property
    def needs_robot(self) -> bool:
        """Whether a feature needs the robot's geometry (link frames or collision spheres)."""
        return bool(self.cond_kinematics or self.clearance_scales)

    def prior(self) -> spectral.SpectralPrior:
        return spectral.SpectralPrior(K=self.modes, kappa=self.kappa, alpha=self.alpha, drift=self.drift,
                                      gamma=self.gamma, normalize=True, white=self.white)


def _fourier_features(x: torch.Tensor, B: torch.Tensor) -> list[torch.Tensor]:
    """[sin(2π x B), cos(2π x B)]: random Fourier features of x [..., d] for a fixed B [d, F]."""
    proj = (2 * torch.pi) * (x @ B)
    return [torch.sin(proj), torch.cos(proj)]


class FunctionSpaceDiffusion(nn.Module):
    """Network + spectral prior + normalisation. Rebuilds from `init_args` (saved in checkpoints)."""

    def __init__(self, dof: int, config: dict, q_lower: list[float], q_upper: list[float],
                 scale: list[float] | None = None, train_N: int = 64, obstacles: dict | None = None,
                 robot: str | None = None, data_range: list[list[float]] | None = None):
        super().__init__()
        config = {**config, "clearance_scales": tuple(config.get("clearance_scales", ()))}
        self.init_args = dict(dof=dof, config=dict(config), q_lower=list(q_lower), q_upper=list(q_upper),
                              scale=None if scale is None else list(scale), train_N=train_N, obstacles=obstacles)
        # only when given, so that earlier checkpoints' init_args still match
        if robot is not None:
            self.init_args["robot"] = robot
        if data_range is not None:  # the training data's per-joint [min, max], for `clamp_to_data`
            self.init_args["data_range"] = [list(map(float, r)) for r in data_range]
        self.register_buffer("data_range", None if data_range is None else torch.tensor(data_range, dtype=torch.float32),
                             persistent=False)  # rebuilt from init_args: earlier state dicts stay loadable
        self.cfg = FSDConfig(**config)
        self._robot = None  # one robot model for the features that need its geometry
        if self.cfg.needs_robot:
            from fsdbench.geometry.robots import make_robot

            if self.cfg.cond_kinematics and robot is None:
                raise UserError("cond_kinematics needs the robot's name (the `robot` init argument)")
            self._robot = make_robot(robot or "pointmass")  # point-mass models may name none
        kin_dim = self._init_kinematics(robot, dof) if self.cfg.cond_kinematics else 0
        n_spheres = self._init_clearance(obstacles) if self.cfg.clearance_scales else 0
        self.dof, self.train_N = dof, train_N
        self._compiled_predict = None  # set by `compile_training`
        self._bf16_training = False  # set by `set_training_precision`
        self.prior = self.cfg.prior()
        K = self.cfg.modes
        if K > train_N - 2:
            raise UserError(f"K={K} modes need a training grid of at least N={K + 2} (got {train_N})")
        self.register_buffer("q_lo", torch.tensor(q_lower, dtype=torch.float32))
        self.register_buffer("q_hi", torch.tensor(q_upper, dtype=torch.float32))
        self.register_buffer("scale", torch.ones(dof) if scale is None else torch.tensor(scale, dtype=torch.float32))
        self.register_buffer("xi_std", self.prior.sine_variances().sqrt().float())  # [K]
        cond_dim = 2 * dof + 2 * self.cfg.cond_fourier + 2 * kin_dim + self.cfg.time_embed
        in_ch = 2 * dof * (1 + self.cfg.pos_features) + 2 * self.cfg.fourier_features + len(self.cfg.clearance_scales) * n_spheres
        g = torch.Generator().manual_seed(1234)
        self.register_buffer("fourier_B", self.cfg.fourier_scale * randn((dof, self.cfg.fourier_features), g),
                             persistent=False)  # rebuilt from the config and the fixed seed
        g_c = torch.Generator().manual_seed(4321)
        self.register_buffer("cond_fourier_B", self.cfg.cond_fourier_scale * randn(
            (2 * dof, self.cfg.cond_fourier), g_c), persistent=False)
        if self.cfg.backbone == "unet":
            from fsdbench.nn.unet import TemporalUNet

            self.net = TemporalUNet(in_ch, dof, cond_dim, base=self.cfg.unet_base)
        else:
            from fsdbench.nn.fno import SpectralOperator

            self.net = SpectralOperator(in_ch, dof, cond_dim, width=self.cfg.width, layers=self.cfg.layers,
                                        modes=K, projection=self.cfg.projection, basis=self.cfg.basis)

    def _init_kinematics(self, robot: str | None, dof: int) -> int:
        """Set up the link-frame conditioning (`cond_kinematics`); returns its size per endpoint."""
        if not hasattr(self._robot, "frame_matrices"):
            raise UserError(f"cond_kinematics needs a robot with link frames; '{robot}' has none: its "
                            f"configuration is already its workspace position")
        if self._robot.dof != dof:
            raise UserError(f"cond_kinematics: robot '{robot}' has {self._robot.dof} joints, the model {dof}")
        return 3 * self._robot.frame_matrices(torch.zeros(1, dof)).shape[-3]

    def _init_clearance(self, obstacles: dict | None) -> int:
        """Set up the clearance features; returns the number of collision spheres. Point-mass models
        saved before the Panda had them name no robot and carry its radius as `robot_radius`."""
        if obstacles is None:
            raise UserError("clearance features need the training obstacles")
        dim = self._robot.workspace_dim
        self._obstacles = {k: torch.tensor(v, dtype=torch.float32).reshape(-1, dim) if k != "sphere_r"
                           else torch.tensor(v, dtype=torch.float32) for k, v in obstacles.items()
                           if k != "robot_radius"}
        radii = [obstacles["robot_radius"]] if "robot_radius" in obstacles else self._robot.sphere_radii
        self._sphere_radii = torch.tensor(radii, dtype=torch.float32)
        return len(self._sphere_radii)

    @torch.compiler.disable  # pytorch-kinematics stays eager inside a compiled training step
    def sphere_clearance(self, q: torch.Tensor) -> torch.Tensor:
        """Signed distance [..., S] of each collision sphere at configurations q [..., dof] to the
        training obstacles (no gradient: a fixed input encoding)."""
        from fsdbench.geometry.primitives import signed_distance

        with torch.no_grad():
            centers = self._robot.spheres(q.detach().float())
            return signed_distance(centers, self._obstacles) - self._sphere_radii

    @torch.compiler.disable  # pytorch-kinematics stays eager inside a compiled training step
    def frame_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Link-frame positions [..., 3F] of configurations q [..., dof] (no gradient)."""
        with torch.no_grad():
            return self._robot.frame_matrices(q.detach().float())[..., :3, 3].flatten(-2)

    # -- normalisation ------------------------------------------------------------------------
    @staticmethod
    def fit_scale(coeffs: torch.Tensor, prior: spectral.SpectralPrior) -> torch.Tensor:
        """Per-channel scale so the data carry the prior's energy: E Σ_k (b_k/s)² = Σ_k Var(ξ b_k)."""
        energy = (coeffs.double() ** 2).sum(dim=1).mean(dim=0)  # [C]
        return (energy / prior.sine_variances().sum()).sqrt().float().clamp_min(1e-6)

    def to_coeffs(self, x: torch.Tensor, q_s: torch.Tensor, q_g: torch.Tensor) -> torch.Tensor:
        """Trajectories [B, N, C] → normalised zero-end coefficients [B, K, C]."""
        x_t = spectral.zero_end(x, q_s, q_g)
        return spectral.dst_coeffs(x_t, self.cfg.modes) / self.scale

    def to_trajectory(self, b: torch.Tensor, q_s: torch.Tensor, q_g: torch.Tensor, N: int) -> torch.Tensor:
        """Normalised coefficients [B, K, C] → trajectories [B, N, C] with exact endpoints."""
        return spectral.from_zero_end(spectral.dst_synth(b * self.scale, N), q_s, q_g)

    def clamp_to_data(self, b: torch.Tensor, q_s: torch.Tensor, q_g: torch.Tensor) -> torch.Tensor:
        """MPD's x̂₀ regulariser in function space: the path of coefficients b [B, K, C] on the
        training grid, clamped per joint to the training data's range (widened to hold the endpoints),
        projected back on the K modes."""
        if self.data_range is None:
            raise UserError("this model records no training-data range (trained before `clamp_x0` existed); "
                            "retrain it to sample with clamp_x0")
        lo, hi = self.data_range
        lo = torch.minimum(lo, torch.minimum(q_s, q_g))[:, None]
        hi = torch.maximum(hi, torch.maximum(q_s, q_g))[:, None]
        x = self.to_trajectory(b, q_s, q_g, self.train_N)
        return self.to_coeffs(torch.minimum(torch.maximum(x, lo), hi), q_s, q_g)

    def normalise_q(self, q):
        return to_unit(q, self.q_lo, self.q_hi)

    def condition(self, q_s, q_g, t):
        qs, qg = self.normalise_q(q_s), self.normalise_q(q_g)
        parts = [qs, qg]
        if self.cfg.cond_fourier:
            parts += _fourier_features(torch.cat([qs, qg], dim=-1), self.cond_fourier_B)
        if self.cfg.cond_kinematics:
            parts += [self.frame_positions(q_s), self.frame_positions(q_g)]
        return torch.cat([*parts, timestep_embedding(t, self.cfg.time_embed)], dim=-1)

    # -- model evaluation ---------------------------------------------------------------------
    def net_input(self, b_t, q_s, q_g, tau):
        """Pointwise input features on the grid τ: x̃_t, the absolute x_t (normalised) and its
        sin/cos octaves."""
        x_in = spectral.dst_synth(b_t, len(tau))
        x_q = spectral.from_zero_end(x_in * self.scale, q_s, q_g, tau)
        x_abs = self.normalise_q(x_q)
        feats = [x_in, x_abs]
        if self.cfg.clearance_scales:
            d = self.sphere_clearance(x_q)
            feats += [torch.tanh(d / s) for s in self.cfg.clearance_scales]
        if self.cfg.pos_features:  # [sin(2^j π x), cos(2^j π x)] for j = 0, 1, ..., in one block
            octave = torch.pi * 2.0 ** torch.arange(self.cfg.pos_features, dtype=x_abs.dtype)
            arg = x_abs[..., None, :] * octave[:, None]  # [B, N, J, C]
            feats.append(torch.stack([torch.sin(arg), torch.cos(arg)], dim=-2).flatten(-3))
        if self.cfg.fourier_features:
            feats += _fourier_features(x_abs, self.fourier_B)
        return torch.cat(feats, dim=-1)

    def predict(self, b_t, t, q_s, q_g, N: int):
        """(x̂₀, ξ̂) as normalised coefficients [B, K, C] from b_t at time t [B], evaluated on N points."""
        ab = cosine_alpha_bar(t)
        a_k = self.prior.alpha_k(ab)[..., None]  # [B, K, 1]
        tau = spectral.grid(N, dtype=b_t.dtype, device=b_t.device)
        inputs, cond = self.net_input(b_t, q_s, q_g, tau), self.condition(q_s, q_g, t)
        low = self._bf16_training and self.training and torch.is_grad_enabled()
        # only the network's products in the lower precision (gradient-taking training calls); the
        # inputs, the analysis of its output, the targets and the losses stay float32
        with torch.autocast(b_t.device.type, dtype=torch.bfloat16) if low else nullcontext():
            out = self.net(inputs, tau, cond)
        out = out.float()
        # the output is a function; its zero-end part's first K modes are the prediction
        out_b = spectral.dst_coeffs(out - endpoint_line(out, tau), self.cfg.modes)
        sa, s1 = a_k.sqrt(), (1 - a_k).sqrt()
        if self.cfg.target == "x0":
            x0 = out_b
            xi = (b_t - sa * x0) / s1
        elif self.cfg.target == "v":
            # in whitened units (divide by the noise std per mode): v = √α ε − √(1−α) x₀/σ_k
            sd = self.xi_std[:, None]
            x0 = sa * b_t - s1 * out_b * sd
            xi = s1 * b_t + sa * out_b * sd
        else:
            xi = out_b * self.xi_std[:, None] if self.cfg.target == "eps_white" else out_b
            x0 = (b_t - s1 * xi) / sa
        return x0, xi

    def loss(self, b0, q_s, q_g, generator=None, estimate: bool = False):
        """Algorithm 1 on a batch of normalised clean coefficients b0 [B, K, C]; with `estimate`,
        also the X0Estimate of the batch (the training loop's collision term)."""
        B = b0.shape[0]
        t = rand(B, generator)
        xi = self.prior.sample_xi_coeffs(b0.shape, generator=generator)
        a_k = self.prior.alpha_k(cosine_alpha_bar(t))[..., None]
        b_t = a_k.sqrt() * b0 + (1 - a_k).sqrt() * xi
        if self.cfg.collision_loss_rollout:
            b_t = self._rollout_inputs(b0, b_t, xi, a_k, t, q_s, q_g, generator)
        x0_hat, xi_hat = self._training_predict(b_t, t, q_s, q_g, self.train_N)
        loss = self._target_loss(b0, xi, a_k, x0_hat, xi_hat)
        if not estimate:
            return loss
        from fsdbench.diffusion.training import X0Estimate

        return loss, X0Estimate(t, lambda m: self.to_trajectory(x0_hat[m], q_s[m], q_g[m], self.train_N))

    def compile_training(self) -> None:
        """Run the network evaluation of training steps through torch.compile (inductor): the same
        function with its pointwise ops fused and fewer, larger kernels
        (docs/decisions.md: training-compile). Only the gradient-taking call of `loss` uses it, at
        the fixed training batch and grid, so it compiles once; validation, the rollout's no-grad
        evaluation and sampling stay eager. Call it after any copy of the model (EMA)."""
        self._compiled_predict = torch.compile(self.predict, dynamic=False)

    def set_training_precision(self, precision: str) -> None:
        """"bf16": gradient-taking training calls run the network under bfloat16 autocast (its
        matrix products in bfloat16 with float32 accumulation, the rest float32); "fp32": plain.
        Validation, the rollout's no-grad evaluation and sampling always run float32."""
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {precision!r}")
        self._bf16_training = precision == "bf16"

    @property
    def training_compiled(self) -> bool:
        """Whether training steps run compiled (false before `compile_training` or after a fallback)."""
        return self._compiled_predict is not None

    def _training_predict(self, b_t, t, q_s, q_g, N: int):
        compiled = self._compiled_predict
        if compiled is None or not (self.training and torch.is_grad_enabled()):
            return self.predict(b_t, t, q_s, q_g, N)
        try:
            return compiled(b_t, t, q_s, q_g, N)
        except Exception as err:  # no C++ compiler, an op inductor cannot lower: the eager call
            # below gives the same function (and re-raises any error of the inputs themselves)
            warnings.warn(f"torch.compile failed, training continues eager ({type(err).__name__}: "
                          f"{str(err).splitlines()[0] if str(err) else ''})", stacklevel=2)
            self._compiled_predict = None
            return self.predict(b_t, t, q_s, q_g, N)

    def _rollout_inputs(self, b0, b_t, xi, a_k, t, q_s, q_g, generator):
        """b_t with its low-noise samples rebuilt from the model's own estimate one sampler step
        earlier (see `collision_loss_rollout`), as the η = 1 sampler builds them."""
        low = t < self.cfg.collision_loss_tmax
        if not low.any():
            return b_t
        n = int(low.sum())
        t_prev = (t[low] + self.cfg.collision_loss_rollout * rand(n, generator)).clamp(max=1.0)
        a_prev = self.prior.alpha_k(cosine_alpha_bar(t_prev))[..., None]
        xi_prev = self.prior.sample_xi_coeffs((n, *b0.shape[1:]), generator=generator)
        with torch.no_grad():
            x0_prev, _ = self.predict(a_prev.sqrt() * b0[low] + (1 - a_prev).sqrt() * xi_prev, t_prev,
                                      q_s[low], q_g[low], self.train_N)
        b_t = b_t.clone()
        b_t[low] = a_k[low].sqrt() * x0_prev + (1 - a_k[low]).sqrt() * xi[low]
        return b_t

    def _target_loss(self, b0, xi, a_k, x0_hat, xi_hat):
        if self.cfg.target == "x0":
            return ((x0_hat - b0) ** 2).mean()
        if self.cfg.target == "v":
            sd = self.xi_std[:, None]
            v = (a_k.sqrt() * xi - (1 - a_k).sqrt() * b0) / sd
            v_hat = (a_k.sqrt() * xi_hat - (1 - a_k).sqrt() * x0_hat) / sd
            return ((v_hat - v) ** 2).mean()
        if self.cfg.target == "eps_white":
            return (((xi_hat - xi) / self.xi_std[:, None]) ** 2).mean()
        return ((xi_hat - xi) ** 2).mean()  # ξ-MSE = ‖ξ_θ − ξ‖²_H up to a constant (Parseval)

    def config_dict(self) -> dict:
        return asdict(self.cfg)

