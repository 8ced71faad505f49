"""Batched IRLS Gauss-Newton on se(3) for all instances of a frame (paper §3.3, Eq. 9).

Each instance i minimises
    E_i(T) = sum_terms lambda_{t,i} sum_p alpha_p rho(|r_t(p; T)|)
(alpha_p only on the photometric and rigid terms, as in the paper) with the update
    delta = -(H + damping * diag(H) + epsilon * I)^-1 b,   T <- exp(delta^) T,
where H = sum w J^T J and b = sum w J^T r use the IRLS weights at the current T.
``damping`` starts at its configured value (default 0: plain Gauss-Newton, which converges in a
few steps on the ill-conditioned systems of small, distant objects where diagonal damping
crawls). A step that raises an instance's energy is undone and that instance's damping becomes
max(10 x damping, ``rejected_damping``) (Levenberg-Marquardt); an accepted step divides it by
ten, down to the configured value. An instance stops when its
relative energy decrease falls below ``plateau`` (the paper's early stop) or its damping
exceeds ``max_damping``. In eager torch the loop is plain tensor code, so it is differentiable
end to end; where the energies run in the compiled kernel (no gradient), so does this per-instance
control (fused.GaussNewtonControl, the same steps).

IRLS is a majorise-minimise iteration and converges linearly: on real frames the photometric
background crawls along an almost straight line with steps that shrink by only ~5 % each
(KITTI: 50 steps did not reach the plateau). With ``extrapolate`` (default; off for
``fixed_iterations``), after two accepted plain steps that point the same way and shrink slowly
the next candidate is the SQUAREM extrapolation of the sequence (Varadhan & Roland, Scand. J.
Stat. 2008): the same acceptance test applies (a jump that raises the energy is dropped, at the
cost of one evaluation, and the plain step follows), and only plain steps can end the solve.
``extrapolate=False`` is the paper's plain IRLS Gauss-Newton.

With alpha < 1/2 the penalty is concave in |r| and IRLS weights grow without bound as a residual
goes to zero (w ~ (|r|^2 + eps^2)^(alpha - 1), eps = 1e-5): a few pixels that happen to fit
almost exactly pin the Gauss-Newton model, and the iterates slide along with sub-millimetre
steps (KITTI odometry: 50 steps and still sliding, 18 cm from the true motion over three
frames). ``continuation`` (e.g. 0.01; off by default) is the standard cure for IRLS with such
penalties (Chartrand & Yin, ICASSP 2008): solve first with a large epsilon, then reuse the
result as the start for epsilon / 10, and so on down to ``robust.eps``. Only the path changes:
the last stage minimises the paper's energy, and its covariance is the reported one. It is off
by default (the paper's plain IRLS): on the two KITTI scene-flow frames it once did not help
(PSM-Net SF-all 3.01 -> 3.21 %), and with it the demo's car 2 of pair 14 (35 m ahead, ~250 px)
goes 57 deg off. The fast profile (options.PROFILES) turns it on: within its 20 steps the plain
crawl stops short, the continued solve does not (docs/results.md, "Continuation in the fast
profile"); on odometry pairs with a large motion it helps a lot too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import torch

from drisf_ros.core import fused
from drisf_ros.core.energies import EnergyEvaluator
from drisf_ros.core.energy_rows import InstanceSums
from drisf_ros.core.geometry import se3_exp
from drisf_ros.core.problem import InstanceProblem, compact_problem
from drisf_ros.core.robust import Charbonnier

# The solve re-lays out its points densely when at most this share of the chunk slots is usable.
COMPACT_BELOW = 0.85

# Failure reasons, in the order they are checked.
OK = 'ok'
TOO_FEW_POINTS = 'too_few_points'
ALL_OCCLUDED = 'occluded'
RANSAC_FAILED = 'ransac_failed'
DEGENERATE = 'degenerate'
SOLVE_FAILED = 'cholesky_failed'
NONFINITE = 'nonfinite'
# Not a failure: the object is solved, but the background motion explains it at least as well.
STATIC = 'static'


@dataclass(frozen=True)
class GaussNewtonConfig:
    max_iterations: int = 50
    damping: float = 0.0
    rejected_damping: float = 1e-4
    epsilon: float = 1e-9
    max_damping: float = 1e4
    plateau: float = 1e-6
    fixed_iterations: bool = False
    # SQUAREM extrapolation of IRLS's slow straight-line crawl (module docstring); the largest
    # SqS3 step length |a| (10: a sequence shrinking by q = 0.9 per step is jumped to its limit).
    extrapolate: bool = True
    max_extrapolation: float = 10.0
    # Continuation in the Charbonnier epsilon (module docstring): the solve first runs with this
    # epsilon (e.g. 0.01), then ten times smaller, down to robust.eps. None (default): straight
    # at robust.eps.
    continuation: float | None = None
    # Jacobi-normalised H with an eigenvalue below this is rank deficient (e.g. collinear points).
    degenerate_eigenvalue: float = 1e-6
    # A solution whose rotation standard deviation (any axis, from the covariance) exceeds this is
    # not determined by its data either: more uncertain than a car turns between two frames
    # (10 deg in 0.1 s is a 100 deg/s yaw rate). None: no such test.
    max_rotation_sigma_deg: float | None = 10.0
    covariance: str = 'sandwich'  # or 'gauss_newton': sigma^2 (J^T W J)^-1
    # The reported sandwich covariance also sums the pixel scores over image blocks of this side
    # (px at 1242 px image width, scaled with the width) before their outer products: the
    # cluster-robust estimator, for errors that are correlated between neighbouring pixels (dense
    # flow and stereo match patches: their errors come in regions, not one pixel at a time). An
    # instance on fewer than MIN_COVARIANCE_BLOCKS blocks (too few for the estimator) keeps the
    # per-pixel estimate. 0: per pixel only, as if every pixel's
    # error were independent (docs/results.md has the calibration on the shared odometry
    # sequence). The degenerate tests keep the per-pixel estimate: they ask whether the data
    # determine the motion, not how well.
    covariance_block_px: float = 64.0
    alpha_on_flow: bool = True
    # How the energies are evaluated (core/fused.py): 'auto' (the compiled CPU kernel where it
    # serves, eager torch elsewhere), 'fused' (the kernel or an error) or 'eager'.
    kernel: str = 'auto'
    robust: Charbonnier = field(default_factory=Charbonnier)


@dataclass
class GaussNewtonResult:
    """Per instance: motion (B, 4, 4), covariance (B, 6, 6) in the left tangent [tau, phi] of
    the motion, energy (B,), iterations (B,) long, converged (B,) bool, ok (B,) bool,
    reasons list[str], residual_count (B,)."""

    motion: torch.Tensor
    covariance: torch.Tensor
    energy: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    ok: torch.Tensor
    reasons: list[str]
    residual_count: torch.Tensor


def solve(
    problem: InstanceProblem,
    init: torch.Tensor,
    alpha: torch.Tensor,
    weights: torch.Tensor,
    active: torch.Tensor,
    config: GaussNewtonConfig,
) -> GaussNewtonResult:
    """Solve all instances together.

    init (B, 4, 4) initial motions (RANSAC); alpha (K, C) inlier indicator; weights (B, 3)
    term weights [photometric, rigid, flow]; active (B,) bool, instances to solve (inactive
    ones keep ``init`` and are reported failed by the caller). With ``continuation`` the stages
    share the ``max_iterations`` budget and the reported iterations are their sum.
    """
    # Only points some term can use, of active instances, take part: re-lay them out densely
    # when that drops a good share of the slots (padding, invalid pixels, RANSAC outliers).
    # Once, before any stage.
    usable = problem.valid & ((alpha > 0) | (problem.flow_valid & (not config.alpha_on_flow)))
    usable = usable & active[problem.chunk_instance][:, None]
    if int(usable.sum()) <= COMPACT_BELOW * usable.numel():
        compacted = compact_problem(problem, usable, problem.points0.shape[1], [alpha])
        if compacted is not None:
            problem, (alpha,) = compacted
    schedule = continuation_schedule(config)
    if not schedule:
        return _solve_stage(problem, init, alpha, weights, active, config)
    motion = init
    used = torch.zeros(problem.n_instances, dtype=torch.long, device=init.device)
    # The stages differ only in epsilon: one evaluator of the whole problem serves them all.
    whole = _evaluator(problem, alpha, weights, config)
    for eps in schedule:
        budget = max(1, config.max_iterations - int(used.max()))
        stage = replace(config, robust=replace(config.robust, eps=eps), max_iterations=budget)
        out = _solve_stage(problem, motion, alpha, weights, active, stage, final=False, evaluator=whole.at_penalty(stage.robust))
        motion = torch.where(out.ok[:, None, None], out.motion, motion)
        used = used + out.iterations
    budget = max(1, config.max_iterations - int(used.max()))
    out = _solve_stage(problem, motion, alpha, weights, active, replace(config, max_iterations=budget),
                       evaluator=whole.at_penalty(config.robust))
    out.iterations = out.iterations + used
    # A failed instance keeps the motion it came in with (RANSAC's), as without continuation.
    out.motion = torch.where(out.ok[:, None, None], out.motion, init)
    return out


def _evaluator(problem: InstanceProblem, alpha: torch.Tensor, weights: torch.Tensor, config: GaussNewtonConfig) -> EnergyEvaluator:
    return EnergyEvaluator(problem, alpha, weights, config.robust, alpha_on_flow=config.alpha_on_flow, kernel=config.kernel)


def continuation_schedule(config: GaussNewtonConfig) -> list[float]:
    """The epsilons of the stages before the final one (at robust.eps): continuation, /10, ..."""
    if config.continuation is None or config.fixed_iterations:
        return []
    out, eps = [], float(config.continuation)
    while eps > config.robust.eps * 1.001:
        out.append(eps)
        eps /= 10
    return out


def _solve_stage(
    problem: InstanceProblem,
    init: torch.Tensor,
    alpha: torch.Tensor,
    weights: torch.Tensor,
    active: torch.Tensor,
    config: GaussNewtonConfig,
    *,
    final: bool = True,
    evaluator: EnergyEvaluator | None = None,
) -> GaussNewtonResult:
    """One IRLS Gauss-Newton run at config.robust on the (already compacted) problem;
    ``final=False`` skips the covariance (a continuation stage: only the motions, ok and
    iterations are used). ``evaluator``: the whole problem's, at config.robust, where the
    caller has one.

    The per-instance steps (the damped step or SQUAREM jump, acceptance, damping, the stopping
    tests) are the control's (:class:`_EagerControl`, or fused.GaussNewtonControl where the
    energies run in the compiled kernel); this loop evaluates the candidates, shrinks the
    evaluated chunks as instances stop, and ends with the covariance."""
    dtype = problem.points0.dtype
    device = problem.points0.device
    b = problem.n_instances

    def evaluator_of(p: InstanceProblem, a: torch.Tensor) -> EnergyEvaluator:
        return _evaluator(p, a, weights, config)

    if evaluator is None:
        evaluator = evaluator_of(problem, alpha)
    # Steps evaluate only the chunks of instances still running: once some have stopped, a
    # smaller evaluator over the rest is built (the stopped ones' sums are never read again).
    stepper, stepper_chunks = evaluator, problem.points0.shape[0]
    eye6 = torch.eye(6, dtype=dtype, device=device)

    sums = evaluator.evaluate(init)
    # The per-instance control in the compiled kernel where the energies run there (no
    # gradient to record), else in eager torch (differentiable end to end): same steps.
    control_class = fused.GaussNewtonControl if evaluator.runs_fused(init) else _EagerControl
    control = control_class(init, active, sums.energy, sums.hessian, sums.gradient, config)

    # The last possible step is evaluated with the covariance sums, so instances whose final
    # motion is that step's candidate need no separate evaluation at the solution.
    final_sums: InstanceSums | None = None
    final_from_loop = torch.zeros(b, dtype=torch.bool, device=device)
    for it in range(config.max_iterations):
        if not config.fixed_iterations and not bool(control.running.any()):
            break
        last = final and it == config.max_iterations - 1
        candidate = control.propose()
        sums = stepper.evaluate(candidate, covariance=last)
        accept = control.update(sums.energy, sums.hessian, sums.gradient)
        if last:
            final_sums, final_from_loop = sums, accept.clone()
        if not config.fixed_iterations:
            keep = control.running[problem.chunk_instance]
            n_keep = int(keep.sum())
            if 0 < n_keep <= 0.75 * stepper_chunks:
                stepper = evaluator_of(problem.select_chunks(keep), alpha[keep])
                stepper_chunks = n_keep

    motion, energy, iterations = control.motion, control.energy, control.iterations
    running, solve_failed = control.running, control.solve_failed
    converged = active & ~running & ~solve_failed
    if config.fixed_iterations:
        converged = active & ~solve_failed

    if not final:
        ok = active & ~solve_failed & torch.isfinite(motion).all(-1).all(-1)
        unknown = (eye6 * 1e6).expand(b, 6, 6)
        return GaussNewtonResult(motion, unknown, energy, iterations, converged & ok, ok, [], torch.zeros_like(energy))
    clustered = config.covariance == 'sandwich' and config.covariance_block_px > 0
    if clustered:
        # Per-pixel scores in the problem's own layout: the last step's where it covered every
        # chunk and every instance took it, else one evaluation over every chunk.
        whole = stepper_chunks == problem.points0.shape[0]
        reuse = final_sums is not None and whole and bool(final_from_loop.all())
        at_solution = final_sums if reuse else evaluator.evaluate(motion, covariance=True)
    else:
        at_solution = _sums_at_solution(problem, alpha, motion, evaluator, evaluator_of, final_sums, final_from_loop)
    count = at_solution.residual_count
    reported = block_score_outer(problem, at_solution, config.covariance_block_px) if clustered else None
    cov, degenerate = _covariance(at_solution, config, reported)
    ok = active & ~solve_failed & ~degenerate & torch.isfinite(motion).all(-1).all(-1)
    reasons = []
    for i in range(b):
        if not bool(active[i]):
            reasons.append('inactive')
        elif bool(degenerate[i]):
            # Checked first: a rank-deficient system is also what makes Cholesky fail.
            reasons.append(DEGENERATE)
        elif bool(solve_failed[i]):
            reasons.append(SOLVE_FAILED)
        elif not bool(torch.isfinite(motion[i]).all()):
            reasons.append(NONFINITE)
        else:
            reasons.append(OK)
    # A failed instance keeps its initial motion and gets a covariance that says "unknown".
    motion = torch.where(ok[:, None, None], motion, init)
    motion = torch.where(torch.isfinite(motion), motion, torch.eye(4, dtype=dtype, device=device).expand_as(motion))
    cov = torch.where(ok[:, None, None], cov, eye6 * 1e6)
    return GaussNewtonResult(motion, cov, energy, iterations, converged & ok, ok, reasons, count)


class _EagerControl:
    """The per-instance control of one Gauss-Newton stage in eager torch (gradients flow through
    the motions); fused.GaussNewtonControl is the same in the compiled kernel. ``propose``: the
    damped step, or the SQUAREM jump, and the candidate motions; ``update``: acceptance, the
    extrapolation history, the damping and the stopping tests."""

    def __init__(self, init: torch.Tensor, active: torch.Tensor, energy: torch.Tensor, hess: torch.Tensor,
                 grad: torch.Tensor, config: GaussNewtonConfig) -> None:
        b, dtype, device = init.shape[0], hess.dtype, hess.device
        self.config = config
        self.motion, self.energy, self.hess, self.grad = init, energy, hess, grad
        self.damping = torch.full((b,), config.damping, dtype=dtype, device=device)
        self.running = active.clone()
        self.iterations = torch.zeros(b, dtype=torch.long, device=device)
        self.solve_failed = torch.zeros(b, dtype=torch.bool, device=device)
        self.extrapolate = config.extrapolate and not config.fixed_iterations
        # The last two accepted plain steps (older, newer) and how many of them there are in a row.
        self.older = torch.zeros(b, 6, dtype=dtype, device=device)
        self.newer = torch.zeros(b, 6, dtype=dtype, device=device)
        self.in_a_row = torch.zeros(b, dtype=torch.long, device=device)
        self.eye6 = torch.eye(6, dtype=dtype, device=device)

    def propose(self) -> torch.Tensor:
        config, hess, running = self.config, self.hess, self.running
        a = hess + self.damping[:, None, None] * torch.diag_embed(hess.diagonal(dim1=-2, dim2=-1)) + config.epsilon * self.eye6
        chol, info = torch.linalg.cholesky_ex(a)
        good = info == 0
        chol = torch.where(good[:, None, None], chol, self.eye6.expand_as(chol))
        delta = -torch.cholesky_solve(self.grad[..., None], chol)[..., 0]
        delta = torch.where((good & running)[:, None], delta, torch.zeros_like(delta))
        jump = torch.zeros_like(good)
        if self.extrapolate:
            step, worth = _squarem_jump(self.older, self.newer, config.max_extrapolation)
            jump = running & good & (self.in_a_row >= 2) & worth
            delta = torch.where(jump[:, None], step, delta)
        self.solve_failed = self.solve_failed | (running & ~good)
        self.good, self.jump, self.delta = good, jump, delta
        self.candidate = se3_exp(delta) @ self.motion
        return self.candidate

    def update(self, e_new: torch.Tensor, h_new: torch.Tensor, g_new: torch.Tensor) -> torch.Tensor:
        config, running, good, jump, candidate = self.config, self.running, self.good, self.jump, self.candidate
        energy, damping = self.energy, self.damping
        finite = torch.isfinite(e_new) & torch.isfinite(candidate).all(-1).all(-1)
        accept = running & good & finite & (e_new <= energy)
        if config.fixed_iterations:
            accept = accept | (running & good & finite)
        rel = (energy - e_new) / energy.abs().clamp_min(1e-30)
        self.iterations = self.iterations + running.long()
        self.motion = torch.where(accept[:, None, None], candidate, self.motion)
        self.energy = torch.where(accept, e_new, energy)
        self.hess = torch.where(accept[:, None, None], h_new, self.hess)
        self.grad = torch.where(accept[:, None], g_new, self.grad)
        if self.extrapolate:
            plain_ok = accept & ~jump
            self.older = torch.where(plain_ok[:, None], self.newer, self.older)
            self.newer = torch.where(plain_ok[:, None], self.delta, self.newer)
            self.in_a_row = torch.where(plain_ok, self.in_a_row + 1, torch.zeros_like(self.in_a_row))
        # A rejected jump leaves the damping alone: the next step is the plain one.
        shrunk = torch.where(damping / 10 < config.rejected_damping, torch.full_like(damping, config.damping), damping / 10)
        self.damping = torch.where(jump, damping, torch.where(accept, shrunk, torch.clamp_min(damping * 10, config.rejected_damping)))
        if not config.fixed_iterations:
            # Only a plain step can show the plateau (a jump that gains little says nothing).
            plateau = accept & ~jump & (rel < config.plateau)
            stuck = ~accept & (self.damping > config.max_damping)
            self.running = running & good & ~plateau & ~stuck
        return accept


def _squarem_jump(older: torch.Tensor, newer: torch.Tensor, max_scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The step from the current motion to the SQUAREM extrapolation of the last two accepted
    steps r = older, then newer (B, 6), treated as vectors of one tangent space (they are small),
    and whether it is worth taking (B,) bool.

    With v = newer - r and a = -|r| / |v| (the SqS3 step length, clamped to [-max_scale, -1])
    the extrapolated point is x0 - 2 a r + a^2 v from the motion before r; for steps that shrink
    geometrically by q that is the sequence's limit (a = -1 / (1 - q)). Steps that at least
    halve each time (|a| <= 2) converge fast enough without it; steps that turn (cosine below
    0.9) or grow are not the straight-line crawl the extrapolation models, and a jump there can
    leave the basin (the photometric energy has many).
    """
    v = newer - older
    tiny = torch.finfo(v.dtype).tiny  # norms with a finite gradient at zero (rows that do not jump)
    norm = lambda x: ((x * x).sum(-1) + tiny).sqrt()  # noqa: E731
    n_old, n_new = norm(older), norm(newer)
    ratio = n_old / norm(v)
    a = -ratio.clamp(1.0, max_scale)[:, None]
    straight = (older * newer).sum(-1) > 0.9 * n_old * n_new
    return (-2 * a - 2) * older + (a * a - 1) * v, (ratio > 2.0) & (n_new < n_old) & straight


def _sums_at_solution(problem, alpha, motion, evaluator, evaluator_of, final_sums, final_from_loop) -> InstanceSums:
    """Covariance sums at every instance's final motion: from the last step's evaluation where
    that step was accepted, from a fresh evaluation of the other instances' chunks elsewhere."""
    if final_sums is None or not bool(final_from_loop.any()):
        return evaluator.evaluate(motion, covariance=True)
    rest = ~final_from_loop
    if not bool(rest.any()):
        return final_sums
    keep = rest[problem.chunk_instance]
    others = evaluator_of(problem.select_chunks(keep), alpha[keep]).evaluate(motion, covariance=True)
    return final_sums.where(final_from_loop, others)


# The fewest image blocks the cluster-robust covariance is estimated from (twice the motion's
# dimension); an instance on fewer keeps the per-pixel estimate.
MIN_COVARIANCE_BLOCKS = 12


def block_score_outer(problem: InstanceProblem, sums: InstanceSums, block_px: float) -> torch.Tensor | None:
    """(B, 6, 6) per instance: G / (G - 1) times the sum over its G image blocks of (sum of the
    block's g_p)(...)^T, the cluster-robust middle of the sandwich (with its small-sample
    factor); for an instance on fewer than MIN_COVARIANCE_BLOCKS blocks the per-pixel middle
    ``sums.score_outer``. The pixel scores (``sums.pixel_scores``, (K, 6, C)) are in the
    problem's layout; padding slots hold zero scores. None where ``sums`` has none."""
    pixel_scores = sums.pixel_scores
    if pixel_scores is None or sums.score_outer is None:
        return None
    cam = problem.camera
    side = max(1.0, block_px * cam.width / 1242.0)
    per_row = int(math.ceil(cam.width / side))
    n_blocks = per_row * int(math.ceil(cam.height / side))
    pix = problem.pixels.detach()
    col = (pix[..., 0] / side).floor().clamp(0, per_row - 1).long()
    row = (pix[..., 1] / side).floor().clamp(0, n_blocks // per_row - 1).long()
    key = problem.chunk_instance[:, None] * n_blocks + row * per_row + col  # (K, C)
    # In float64: the block sums' order of summation depends on the thread count, and the
    # covariance should not (a fleet worker with one thread gives the serial replay's figures).
    scores = pixel_scores.detach().to(torch.float64).transpose(1, 2).reshape(-1, 6)
    b = problem.n_instances
    summed = torch.zeros(b * n_blocks, 6, dtype=scores.dtype, device=scores.device).index_add_(0, key.reshape(-1), scores)
    outer = summed[:, :, None] * summed[:, None, :]
    blocks = (summed != 0).any(-1).view(b, n_blocks).sum(1).to(scores.dtype)
    clustered = outer.view(b, n_blocks, 6, 6).sum(1) * (blocks / (blocks - 1).clamp_min(1))[:, None, None]
    enough = blocks >= MIN_COVARIANCE_BLOCKS
    per_pixel = sums.score_outer
    return torch.where(enough[:, None, None], clustered.to(per_pixel.dtype), per_pixel)


def _covariance(sums: InstanceSums, config: GaussNewtonConfig,
                reported_score: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Covariance of the left-tangent error of each motion, and a flag for motions the data do
    not determine: rank-deficient H, or a rotation standard deviation above max_rotation_sigma_deg.
    ``reported_score``: the middle of the sandwich for the returned covariance (block sums,
    :func:`block_score_outer`); the flag is judged on the per-pixel one either way.

    'gauss_newton': sigma^2 (J^T W J)^-1 with sigma^2 = sum w r^2 / (n - 6).
    'sandwich': A^-1 S A^-1 with S = sum_p g_p g_p^T, g_p = sum_terms w J^T r of pixel p, and A
    the Gauss-Newton approximation of the true Hessian of the robust energy (IRLS H plus the
    rho'' correction; H alone where that is not positive definite) — the M-estimator
    covariance, consistent where the IRLS weights are not inverse variances (they are not:
    they depend on the residuals) and where depth noise makes the residuals heteroscedastic.
    """
    hess, count = sums.hessian, sums.residual_count
    b = hess.shape[0]
    dtype = hess.dtype
    h64 = hess.detach().to(torch.float64)
    diag = h64.diagonal(dim1=-2, dim2=-1).clamp_min(1e-300)
    scale = diag.rsqrt()
    normed = h64 * scale[:, :, None] * scale[:, None, :]
    finite = torch.isfinite(normed).all(-1).all(-1)
    normed = torch.where(finite[:, None, None], normed, torch.eye(6, dtype=torch.float64, device=h64.device).expand_as(normed))
    eig = torch.linalg.eigvalsh(normed)
    degenerate = ~finite | (eig[:, 0] < config.degenerate_eigenvalue) | (count < 6)
    eye6 = torch.eye(6, dtype=dtype, device=hess.device)
    h_safe = torch.where(degenerate[:, None, None], eye6.expand(b, 6, 6), hess)
    h_inv = torch.linalg.inv(h_safe)
    if config.covariance == 'sandwich':
        s = sums.score_outer
        true_h = h_safe + torch.where(degenerate[:, None, None], torch.zeros_like(h_safe), sums.curvature)
        _, not_pd = torch.linalg.cholesky_ex(true_h)
        a_inv = torch.where((not_pd == 0)[:, None, None], torch.linalg.inv(torch.where((not_pd == 0)[:, None, None], true_h, h_safe)), h_inv)
        cov = a_inv @ s @ a_inv
    else:
        sigma2 = sums.weighted_sq / (count - 6).clamp_min(1)
        cov = sigma2[:, None, None] * h_inv
    cov = 0.5 * (cov + cov.transpose(1, 2))
    if config.max_rotation_sigma_deg is not None:
        # Nearly rank-deficient systems pass the eigenvalue test or fail it by rounding (a small,
        # distant object whose depth the data barely fix); their covariance says so either way.
        rotation_var = cov.detach().diagonal(dim1=-2, dim2=-1)[:, 3:].amax(-1)
        degenerate = degenerate | ~(rotation_var <= math.radians(config.max_rotation_sigma_deg) ** 2)
    if reported_score is not None and config.covariance == 'sandwich':
        cov = a_inv @ reported_score.to(a_inv.dtype) @ a_inv
        cov = 0.5 * (cov + cov.transpose(1, 2))
    return cov, degenerate

