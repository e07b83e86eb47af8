"""Gradient refinement of tool pose and joints through a differentiable renderer.

State per hypothesis: ``T_camera_shaft`` and model joints ``q``.  Parameterisation (explicit):

* rotation: ``R = Exp(omega) R0`` with ``omega`` an axis-angle increment in the camera frame
  (on the manifold, never a re-orthonormalised matrix);
* translation: ``t = t0 + delta`` (camera frame, metres);
* joints: ``q = limits.from_unbounded(u)`` -- a smooth bijection onto the coupled dVRK limits
  (``joint_param="bounded"``), or a projection after each step (``joint_param="project"``).

Adam with per-group learning rates, batched over hypotheses with per-hypothesis state
(each hypothesis stops on its own).  Presets: ``paper`` (the seed's schedule) and ``fast``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from .geometry import axis_angle_to_matrix, rotvec_to_matrix
from .objective import LossWeights, Observation, hard_iou_arrays, hard_iou_of, loss_terms, total_loss
from .render.base import RenderOutput, RenderSettings


@dataclass
class RefineConfig:
    max_iters: int = 40
    lr_rot: float = 0.02            # rad per step (Adam)
    lr_trans: float = 1.0e-3        # m
    lr_depth: float = 2.0e-3        # m, camera z
    lr_joint: float = 0.03          # in the unbounded joint coordinate
    joint_param: str = "bounded"    # "bounded" | "project"
    lr_decay: float = 0.93          # per-step exponential decay (fast); paper uses a plateau schedule
    plateau: tuple[float, int] | None = None    # (factor, patience) -> ReduceLROnPlateau per hypothesis
    tol: float = 1e-6               # stop when the loss changed less than tol over `window` steps
    window: int = 6
    trans_grad_clip: float | None = None
    weights: LossWeights = field(default_factory=LossWeights)
    render: RenderSettings = field(default_factory=lambda: RenderSettings(want_depth=False))
    optimize_joints: bool = True

    @classmethod
    def preset(cls, name: str) -> "RefineConfig":
        if name == "fast":
            return cls()
        if name == "paper":
            # SurgiPose: plateau schedule (x0.5, patience 20), stop when |dloss| < 1e-7 over 10 its,
            # translation gradient clamp +-0.02, joint lr 1e-3, SSIM+MSE loss (alpha 0.8)
            return cls(max_iters=300, lr_rot=0.01, lr_trans=1e-3, lr_depth=1e-3, lr_joint=1e-3, joint_param="project",
                       lr_decay=1.0, plateau=(0.5, 20), tol=1e-7, window=10, trans_grad_clip=0.02,
                       weights=LossWeights(rgb=1.0, silhouette=0.0, mask_mse=0.0))
        raise ValueError(f"unknown refine preset '{name}' (fast | paper)")


@dataclass
class RefineResult:
    T_camera_shaft: torch.Tensor      # (B, 4, 4)
    q: torch.Tensor                   # (B, 3)
    loss: torch.Tensor                # (B,) final total loss
    terms: dict                       # final per-term losses (B,)
    history: np.ndarray               # (iters, B)
    iterations: np.ndarray            # (B,) iterations used
    reason: list                      # per hypothesis: converged | max_iters | failed:<why>
    ok: np.ndarray                    # (B,) bool
    normal: tuple | None = None       # refine_lm, analytic path without a contour term: (J^T J (9, 9), cost) of the
                                      # image residuals at the final state where they were computed (always with
                                      # refine_lm's normal=True): surgipose.smooth.view_information's for the same
                                      # crops and settings

    def best(self) -> int:
        l = self.loss.clone()
        l[~torch.as_tensor(self.ok)] = float("inf")
        return int(torch.argmin(l))


class RefineError(ValueError):
    pass


def check_inputs(T0: torch.Tensor, q0: torch.Tensor, obs: Observation):
    if obs.mask.ndim != 2:
        raise RefineError(f"mask must be 2-D, got shape {tuple(obs.mask.shape)}")
    if obs.rgb is not None and tuple(obs.rgb.shape[:2]) != tuple(obs.mask.shape):
        raise RefineError(f"image {tuple(obs.rgb.shape[:2])} and mask {tuple(obs.mask.shape)} differ in size")
    if float(obs.mask.sum()) < 1:
        raise RefineError("empty mask: no tool pixels to fit")
    if not (torch.isfinite(T0).all() and torch.isfinite(q0).all()):
        raise RefineError("initial state contains NaN or inf")


def _views(K, obs, dtype, device):
    """Normalise (K, obs) or ([K...], [obs...]) to a list of (K (3,3), Observation) crops."""
    if isinstance(obs, (list, tuple)):
        return [(torch.as_tensor(k, dtype=dtype, device=device), o) for k, o in zip(K, obs)]
    return [(torch.as_tensor(K, dtype=dtype, device=device), obs)]


def _view_terms(renderer, views, T, q, w, settings):
    """Loss terms averaged over the crops (each crop's terms are pixel-averaged)."""
    acc = {}
    for K, o in views:
        out = renderer.render(T, q, K.expand(len(T), 3, 3), tuple(o.mask.shape), settings)
        for k, v in loss_terms(out, o, w).items():
            acc[k] = acc.get(k, 0.0) + v / len(views)
    return acc


def refine(renderer, model, K: torch.Tensor, obs: Observation, T0: torch.Tensor, q0: torch.Tensor,
           cfg: RefineConfig | None = None, prior: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None
           ) -> RefineResult:
    """Refine B hypotheses (T0 (B,4,4), q0 (B,3)) against one observation crop with intrinsics K (3,3)
    (or several crops of the same image: lists of K and Observation, e.g. the whole mask at low
    resolution for the shaft axis plus the distal end at high resolution for the wrist and jaws).

    ``prior``: optional (T_prev (4,4), q_prev (3,), sigmas (4,) = [rot rad, trans m, depth m, joint rad])
    adding ``weights.prior * ||(state - prev) / sigma||^2`` (a temporal prior from the tracker)."""
    cfg = cfg or RefineConfig()
    dtype = torch.float64 if T0.dtype == torch.float64 else torch.float32
    device = T0.device
    T0 = T0.to(dtype).reshape(-1, 4, 4)
    B = T0.shape[0]
    q0 = torch.as_tensor(q0, dtype=dtype, device=device).reshape(-1, 3).expand(B, 3)
    views = _views(K, obs, dtype, device)
    for _, o in views:
        check_inputs(T0, q0, o)
    lim = model.spec.limits
    R0, t0 = T0[:, :3, :3], T0[:, :3, 3]
    if (t0[:, 2] <= 0).all():
        raise RefineError("every hypothesis puts the tool behind the camera (z <= 0)")
    omega = torch.zeros(B, 3, dtype=dtype, device=device, requires_grad=True)
    dxy = torch.zeros(B, 2, dtype=dtype, device=device, requires_grad=True)
    dz = torch.zeros(B, 1, dtype=dtype, device=device, requires_grad=True)
    q0p = lim.project(q0)
    u = (lim.to_unbounded(q0p) if cfg.joint_param == "bounded" else q0p.clone()).detach().requires_grad_(True)
    groups = [{"params": [omega], "lr": cfg.lr_rot}, {"params": [dxy], "lr": cfg.lr_trans},
              {"params": [dz], "lr": cfg.lr_depth}]
    if cfg.optimize_joints:
        groups.append({"params": [u], "lr": cfg.lr_joint})
    opt = torch.optim.Adam(groups)
    lr_scale = torch.ones(B, dtype=dtype)   # per-hypothesis plateau scaling
    best_loss = torch.full((B,), float("inf"), dtype=dtype)
    bad_steps = torch.zeros(B, dtype=torch.long)

    active = torch.ones(B, dtype=torch.bool)
    iters = np.zeros(B, dtype=int)
    reason = ["max_iters"] * B
    hist = []
    w = cfg.weights

    def state():
        R = axis_angle_to_matrix(omega) @ R0
        t = t0 + torch.cat([dxy, dz], 1)
        T = torch.zeros(B, 4, 4, dtype=dtype, device=device)
        T[:, :3, :3] = R
        T[:, :3, 3] = t
        T[:, 3, 3] = 1
        q = lim.from_unbounded(u) if cfg.joint_param == "bounded" else u
        return T, q

    for it in range(cfg.max_iters):
        opt.zero_grad()
        T, q = state()
        terms = _view_terms(renderer, views, T, q, w, cfg.render)
        if prior is not None and w.prior > 0:
            Tp, qp, sig = prior
            dR = (T[:, :3, :3] - Tp[:3, :3].to(dtype)).pow(2).sum((1, 2)) / (2 * sig[0] ** 2)
            dt = (T[:, :2, 3] - Tp[:2, 3].to(dtype)).pow(2).sum(1) / sig[1] ** 2 + (T[:, 2, 3] - Tp[2, 3]) ** 2 / sig[2] ** 2
            dq = (q - qp.to(dtype)).pow(2).sum(1) / sig[3] ** 2
            terms["prior"] = (dR + dt + dq) * 1e-3
        loss = total_loss(terms, w)
        lval = loss.detach()
        if not torch.isfinite(lval).all():
            bad = ~torch.isfinite(lval)
            for i in torch.nonzero(bad & active).flatten().tolist():
                reason[i] = "failed:non-finite loss"
            active &= ~bad
            loss = torch.where(bad, torch.zeros_like(loss), loss)
        hist.append(lval.cpu().numpy())
        if not active.any():
            break
        (loss * active.to(dtype)).sum().backward()
        with torch.no_grad():
            for p in (omega, dxy, dz, u):
                if p.grad is not None:
                    p.grad[~active] = 0
                    p.grad.nan_to_num_(0.0)
            if cfg.trans_grad_clip is not None:
                dxy.grad.clamp_(-cfg.trans_grad_clip, cfg.trans_grad_clip)
                dz.grad.clamp_(-cfg.trans_grad_clip, cfg.trans_grad_clip)
            # per-hypothesis lr scale is applied by scaling gradients' step: Adam is scale-invariant in
            # the gradient, so we scale the update through a saved copy
            before = [p.detach().clone() for p in (omega, dxy, dz, u)]
        opt.step()
        with torch.no_grad():
            decay = cfg.lr_decay ** (it + 1)
            for p, b0 in zip((omega, dxy, dz, u), before):
                step = p - b0
                scale = (lr_scale * decay).view(-1, *([1] * (p.ndim - 1))).to(dtype)
                p.copy_(b0 + step * scale * active.view(-1, *([1] * (p.ndim - 1))).to(dtype))
            if cfg.joint_param == "project":
                u.copy_(lim.project(u))
            if cfg.plateau is not None:
                factor, patience = cfg.plateau
                improved = lval < best_loss - 1e-12
                best_loss = torch.where(improved, lval, best_loss)
                bad_steps = torch.where(improved, torch.zeros_like(bad_steps), bad_steps + 1)
                hit = bad_steps > patience
                lr_scale = torch.where(hit, lr_scale * factor, lr_scale)
                bad_steps[hit] = 0
        iters[active.numpy()] = it + 1
        if len(hist) > cfg.window:
            change = np.abs(hist[-1] - hist[-1 - cfg.window])
            done = torch.as_tensor(change < cfg.tol) & active
            for i in torch.nonzero(done).flatten().tolist():
                reason[i] = "converged"
            active &= ~done
            if not active.any():
                break
    with torch.no_grad():
        T, q = state()
        # final evaluation at the returned state
        terms = {k: v.detach() for k, v in _view_terms(renderer, views, T, q, w, cfg.render).items()}
        loss = total_loss(terms, replace(w, prior=0.0))
    ok = torch.isfinite(loss).numpy() & torch.isfinite(T).all(-1).all(-1).numpy() & (T[:, 2, 3] > 0).numpy()
    for i in np.nonzero(~ok)[0]:
        if not reason[i].startswith("failed"):
            reason[i] = "failed:invalid final state"
    return RefineResult(T.detach(), q.detach(), loss.detach(), terms, np.array(hist), iters, reason, ok)


# ----------------------------------------------------------------------------- Levenberg-Marquardt

@dataclass
class LMConfig:
    """Gauss-Newton / Levenberg-Marquardt on the pixel residuals (silhouette, colour, parts) with a
    finite-difference Jacobian from one batched forward render of the 9 perturbed states."""

    max_iters: int = 8
    lam0: float = 1e-3
    tol: float = 1e-7                 # stop when the relative cost decrease is below tol
    max_tries: int = 3                # steps tried per iteration (the damping x10 after each rejected one); none
                                      # improving the cost ends the fit ("converged")
    jacobian: str = "analytic"        # "analytic" (renderers with a Gauss-Newton kernel) or "fd"
    w_prior_q: float = 0.0            # weight of |q - q_ref|^2 (rad^2): holds joints the image cannot see
    w_prior_rot: float = 0.0          # weight of |log(R R_ref^T)|^2 (rad^2): holds the shaft rotation near its start
                                      # where the image is ambiguous (both priors: refine_lm; the batched LM fits the image alone)
    # the jaws touch at jaw = 0 (both tool models' closed pose); a silhouette cannot show them closing
    # further (the render would interpenetrate, so an eroded mask is "explained" by squeezing the jaws:
    # -4 deg on average over closed-jaw frames of noisy masks), so the fit holds jaw >= jaw_min
    # (None: down to the dVRK limit, -20 deg)
    jaw_min: float | None = 0.0
    steps: tuple = (5e-4, 2e-5, 4e-5, 1e-3)     # FD steps: rotation rad, lateral m, depth m, joints rad
    w_sil: float = 1.0
    w_rgb: float = 0.0
    w_parts: float = 0.5
    w_contour: float = 0.0            # outline-to-mask distance term (renderers with ``supports_contour``)
    # a mask dilated or eroded as a whole (a segmenter's boundary bias, a noisy mask's 1 px) fitted by
    # moving the tool: opening a hidden jaw, moving in depth.  offset_prior (None: off) >= 0 makes the
    # outline's uniform shift a nuisance the fit solves for and discards, with a prior of offset_prior x
    # its own information (renderers with ``supports_offset``; the reported loss stays the plain cost)
    offset_prior: float | None = None
    # sharp edges for the final fit: the soft silhouette's area grows with edge curvature x sigma^2
    # (a rounded end gains pi^2 sigma^2 / 6 px per px of radius), which the fit pays back by moving
    # the tool away -- a depth bias of ~0.9 mm at sigma 0.7 px vs ~0.2 mm at 0.35 px on 128^2 crops
    render: RenderSettings = field(default_factory=lambda: RenderSettings(sigma_px=0.35, want_depth=False))

    @property
    def uses_rgb(self) -> bool:
        """Whether the fit reads the colour crop (callers can skip making it otherwise)."""
        return self.w_rgb > 0


def fit_limits(model, cfg: LMConfig):
    """The joint limits a Levenberg-Marquardt fit keeps to: the model's coupled dVRK limits with the
    jaw held at ``cfg.jaw_min`` or above."""
    lim = model.spec.limits
    if cfg.jaw_min is None or cfg.jaw_min <= lim.jaw[0]:
        return lim
    return replace(lim, jaw=(min(float(cfg.jaw_min), lim.jaw[1]), lim.jaw[1]))


def _apply_np(T, q, dx, lim):
    """numpy float64 states T (..., 4, 4), q (..., 3) with increments dx (..., 9) = [omega, dt, dq]
    applied (R = Exp(omega) R, t = t + dt, q = q + dq, projected onto ``lim``) -> new (T, q)."""
    Tn = np.array(T, dtype=np.float64)
    Tn[..., :3, :3] = rotvec_to_matrix(dx[..., :3]) @ Tn[..., :3, :3]
    Tn[..., :3, 3] += dx[..., 3:6]
    return Tn, lim.project(q + dx[..., 6:9])


def _apply(T0: torch.Tensor, q0: torch.Tensor, x: torch.Tensor):
    """states (N, 9) increments [omega(3), t(3), dq(3)] on (T0, q0) -> (T (N,4,4), q (N,3))."""
    R = axis_angle_to_matrix(x[:, :3]) @ T0[:3, :3]
    T = torch.zeros(len(x), 4, 4, dtype=T0.dtype)
    T[:, :3, :3] = R
    T[:, :3, 3] = T0[:3, 3] + x[:, 3:6]
    T[:, 3, 3] = 1
    return T, q0 + x[:, 6:9]


def _residuals(out, obs: Observation, cfg: LMConfig) -> torch.Tensor:
    v = obs.valid.to(out.alpha.dtype) if obs.valid is not None else torch.ones_like(obs.mask)
    npx = float(v.sum().clamp_min(1))
    res = [((out.alpha - obs.mask) * v).reshape(len(out.alpha), -1) * math.sqrt(cfg.w_sil / npx)]
    if cfg.w_rgb > 0 and obs.rgb is not None and out.rgb is not None:
        tgt = obs.rgb * obs.mask[..., None]
        res.append(((out.rgb - tgt) * v[..., None]).reshape(len(out.alpha), -1) * math.sqrt(cfg.w_rgb / (3 * npx)))
    if cfg.w_parts > 0 and obs.parts is not None and out.part_alpha is not None:
        res.append(((out.part_alpha - obs.parts) * v).reshape(len(out.alpha), -1) * math.sqrt(cfg.w_parts / npx))
    return torch.cat(res, 1)


def valid_pixels(o: Observation) -> tuple[np.ndarray, float]:
    """An observation's validity as a float64 array (all ones without one) and its pixel count (at
    least 1): the Levenberg-Marquardt silhouette cost is the squared residual summed over the valid
    pixels / that count (/ the number of crops)."""
    v = o.valid.double().numpy() if o.valid is not None else np.ones(tuple(o.mask.shape))
    return v, max(float(v.sum()), 1.0)


def _terms_np(alphas, prep) -> dict:
    """:func:`loss_terms`' silhouette terms (silhouette, mask_mse; averaged over the crops) in numpy,
    from renders ``alphas`` and the analytic path's prepared views (mask, validity: float64)."""
    sil = mse = 0.0
    for a, (_, m, _, v, _, _) in zip(alphas, prep):
        am = a * m
        sil += 1.0 - float((am * v).sum()) / max(float(((a + m - am) * v).sum()), 1e-6)
        mse += float(((a - m) ** 2 * v).sum()) / max(float(v.sum()), 1.0)
    nv = len(alphas)
    return {"silhouette": torch.tensor([sil / nv], dtype=torch.float64),
            "mask_mse": torch.tensor([mse / nv], dtype=torch.float64)}


def refine_lm(renderer, model, K: torch.Tensor, obs: Observation, T0: torch.Tensor, q0: torch.Tensor,
              cfg: LMConfig | None = None, terms: bool | str = True, normal: bool = False) -> RefineResult:
    """Refine ONE hypothesis (T0 (4,4) or (1,4,4), q0 (3,)) with Levenberg-Marquardt.  With
    ``cfg.w_prior_q > 0`` the joints are pulled toward their starting value q0 (projected), with
    ``cfg.w_prior_rot > 0`` the rotation toward T0's; the reported loss is the image cost alone.
    ``terms`` False: the result's ``terms`` (silhouette terms, hard IoU) are left empty, for callers
    that use only the state, the loss and the history; "iou": the hard IoU alone.  ``normal``: the analytic
    path (without a contour term) also computes the image's normal equations at the last step's state, so
    that the result's ``normal`` holds them at the final state (the fit's information)."""
    if terms not in (True, False, "iou"):
        raise ValueError(f"refine_lm terms must be True, False or 'iou', not {terms!r}")
    want_terms, iou_only = bool(terms), terms == "iou"
    cfg = cfg or LMConfig()
    dtype = torch.float64
    T0 = torch.as_tensor(T0, dtype=dtype).reshape(4, 4)
    q0 = torch.as_tensor(q0, dtype=dtype).reshape(3)
    views = [(k, Observation(o.mask.to(dtype), None if o.rgb is None else o.rgb.to(dtype), o.valid,
                             None if o.parts is None else o.parts.to(dtype))) for k, o in _views(K, obs, dtype, "cpu")]
    for _, o in views:
        check_inputs(T0[None], q0[None], o)
    if T0[2, 3] <= 0:
        raise RefineError("the hypothesis puts the tool behind the camera (z <= 0)")

    lim = fit_limits(model, cfg)
    q0 = lim.project(q0)
    nv = len(views)
    analytic = (getattr(renderer, "has_gauss_newton", False) and cfg.jacobian == "analytic"
                and not (cfg.w_parts > 0 and any(o.parts is not None for _, o in views))
                and (cfg.w_rgb == 0 or getattr(renderer, "gauss_newton_colour", True)))

    contour = cfg.w_contour > 0 and getattr(renderer, "supports_contour", False)
    offset = cfg.offset_prior is not None and getattr(renderer, "supports_offset", False)
    last_normal = []
    if analytic:
        # normal equations straight from the kernel (exact derivatives, no J in memory); the state is
        # numpy float64 throughout (no per-iteration tensor conversions)
        prep = []
        for k, o in views:
            v, npx = valid_pixels(o)
            use_rgb = cfg.w_rgb > 0 and o.rgb is not None
            prep.append((k.numpy(), o.mask.numpy(), (o.rgb * o.mask[..., None]).numpy() if use_rgb else None, v,
                         math.sqrt(cfg.w_sil / (npx * nv)), math.sqrt(cfg.w_rgb / (3 * npx * nv)) if use_rgb else 0.0))

        def lm_eval(T, q, want_j):
            JtJ, g, cost, img, alphas = np.zeros((9, 9)), np.zeros(9), 0.0, 0.0, []
            for k, m, tgt, v, ws, wr in prep:
                extra = {"terms": {}} if contour or offset else {}
                if contour:
                    extra["w_contour"] = cfg.w_contour
                if offset:
                    extra["offset_prior"] = cfg.offset_prior
                a, b, c, al = renderer.gauss_newton(T, q, k, m, tgt, v, ws, wr, want_j, cfg.render.sigma_px,
                                                    cfg.render.depth_tau, **extra)
                JtJ, g, cost = JtJ + a, g + b, cost + c
                img += c - sum(extra["terms"].values()) if extra else c
                alphas.append(torch.from_numpy(al))
            if want_j and not contour:
                last_normal[:] = [T, JtJ, cost]        # the image's normal equations at this state (before priors)
            return (JtJ, g) if want_j else None, cost, (alphas, img)

        def step(T, q, dx):
            return _apply_np(T, q, dx, lim)
    else:
        h = torch.tensor([cfg.steps[0]] * 3 + [cfg.steps[1]] * 2 + [cfg.steps[2]] + [cfg.steps[3]] * 3, dtype=dtype)

        def resid(T, q, keep=False):
            outs = [renderer.render(T, q, k, tuple(o.mask.shape), cfg.render) for k, o in views]
            r = torch.cat([_residuals(out, o, cfg) / math.sqrt(nv) for out, (_, o) in zip(outs, views)], 1)
            return (r, outs) if keep else r

        def lm_eval(T, q, want_j):
            r, outs = resid(T[None], q[None], keep=True)
            r = r[0]
            ne = None
            if want_j:
                Tp, qp = _apply(T, q, torch.diag(h))
                J = ((resid(Tp, qp) - r) / h[:, None]).T           # (N, 9) forward differences
                ne = ((J.T @ J).numpy(), (J.T @ r).numpy())
            return ne, float(r @ r), ([o.alpha[0] for o in outs], float(r @ r))

        def step(T, q, dx):
            Tn, qn = _apply(T, q, torch.from_numpy(dx)[None])
            return Tn[0], lim.project(qn)[0]

    if cfg.w_prior_q > 0 or cfg.w_prior_rot > 0:
        # priors toward the start: joints r_q = sqrt(w_q) (q - q0), J = sqrt(w_q) on the joint columns;
        # rotation r_R = sqrt(w_R) vee(R R0^T) (the rotation vector, to first order), J = sqrt(w_R) on omega
        qr, Rr = q0.numpy().copy(), T0.numpy()[:3, :3].copy()
        lm_eval_img, w_p, w_r = lm_eval, cfg.w_prior_q, cfg.w_prior_rot

        def lm_eval(T, q, want_j):
            ne, cost, alphas = lm_eval_img(T, q, want_j)
            d = np.asarray(q) - qr
            M = np.asarray(T)[:3, :3] @ Rr.T
            w = 0.5 * np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
            if ne is not None:
                JtJ, g = ne[0].copy(), ne[1].copy()
                JtJ[6:, 6:] += w_p * np.eye(3)
                g[6:] += w_p * d
                JtJ[:3, :3] += w_r * np.eye(3)
                g[:3] += w_r * w
                ne = (JtJ, g)
            return ne, cost + w_p * float(d @ d) + w_r * float(w @ w), alphas

    lam = cfg.lam0
    hist, reason, it = [], "max_iters", 0
    Tc, qc = (T0.numpy(), q0.numpy()) if analytic else (T0, q0)
    with torch.no_grad():
        ne, cost, (alphas, img_cost) = lm_eval(Tc, qc, cfg.max_iters > 0 or normal)   # max_iters 0: the cost alone
        at_state = list(last_normal)     # the image's normal equations at the current state, where computed
        hist.append(cost)
        for it in range(1, cfg.max_iters + 1):
            if ne is None:
                ne = lm_eval(Tc, qc, True)[0]
            JtJ, g = ne
            improved = False
            for _ in range(cfg.max_tries):
                A = JtJ + lam * np.diag(np.maximum(np.diag(JtJ), 1e-12))
                try:
                    dx = -np.linalg.solve(A, g)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                Tn, qn = step(Tc, qc, dx)
                # the analytic pass gives the next normal equations with the cost (the last needs none)
                ne_n, cn, al_n = lm_eval(Tn, qn, analytic and (it < cfg.max_iters or normal))
                if math.isfinite(cn) and cn < cost:
                    rel = (cost - cn) / max(cost, 1e-30)
                    Tc, qc, cost, ne, (alphas, img_cost) = Tn, qn, cn, ne_n, al_n
                    at_state = list(last_normal)
                    lam = max(lam / 3, 1e-7)
                    improved = True
                    break
                lam *= 10
            hist.append(cost)
            if not improved:
                reason = "converged"
                break
            if rel < cfg.tol:
                reason = "converged"
                break
        # silhouette terms and the hard IoU of the last crop at the final state, from its render
        terms = {}
        if want_terms and not iou_only:
            if analytic:
                terms = _terms_np([al.numpy() for al in alphas], prep)
            else:
                for al, (_, o) in zip(alphas, views):
                    for k, v in loss_terms(RenderOutput(al[None], None, None, None), o, LossWeights(rgb=0.0)).items():
                        terms[k] = terms.get(k, 0.0) + v / nv
        if want_terms:          # (the analytic path's prepared float64 mask and validity)
            iou = (hard_iou_arrays(alphas[-1].numpy(), prep[-1][1], prep[-1][3]) if analytic
                   else hard_iou_of(alphas[-1], views[-1][1]))
            terms["hard_iou"] = torch.tensor([iou])
    normal = (at_state[1], at_state[2]) if at_state and at_state[0] is Tc else None
    Tc, qc = torch.as_tensor(Tc), torch.as_tensor(qc)
    ok = np.array([math.isfinite(cost) and bool(torch.isfinite(Tc).all()) and float(Tc[2, 3]) > 0])
    # loss: the image residual cost alone (no prior, no contour term), comparable across calls
    return RefineResult(Tc[None], qc[None], torch.tensor([img_cost]), terms, np.array(hist)[:, None], np.array([it]),
                        [reason], ok, normal)


def refine_lm_batch(renderer, model, K, obs, T0, q0, cfg: LMConfig | None = None):
    """Levenberg-Marquardt on B hypotheses at once (silhouette residuals; renderers with
    ``gauss_newton_batch``): each hypothesis keeps its own damping and accepts or rejects its own
    steps, while one kernel pass per view and iteration serves them all.  ``T0`` (B, 4, 4), ``q0``
    (B, 3) -> (T (B, 4, 4), q (B, 3), image cost (B,)) as float64 numpy; states put behind the camera
    get cost inf.  The coarse estimator uses it to widen the basin of many hypotheses cheaply."""
    if not (getattr(renderer, "has_gauss_newton", False) and hasattr(renderer, "gauss_newton_batch")):
        raise RefineError(f"{type(renderer).__name__} has no batched Gauss-Newton kernel")
    cfg = cfg or LMConfig()
    views = []
    for k, o in _views(K, obs, torch.float64, "cpu"):
        views.append((k.numpy().reshape(3, 3), o.mask.double().numpy(), *valid_pixels(o)))
    nv = len(views)
    lim = fit_limits(model, cfg)
    T = np.array(T0, dtype=np.float64).reshape(-1, 4, 4)
    q = lim.project(np.array(q0, dtype=np.float64).reshape(-1, 3))
    nB = len(T)

    def evaluate(Tb, qb, want_j):
        JtJ, g, c = np.zeros((len(Tb), 9, 9)), np.zeros((len(Tb), 9)), np.zeros(len(Tb))
        for k, m, v, npx in views:
            a, b, cc, _ = renderer.gauss_newton_batch(Tb, qb, k, m, None, v, math.sqrt(cfg.w_sil / (npx * nv)), 0.0,
                                                      want_j, cfg.render.sigma_px, cfg.render.depth_tau)
            JtJ, g, c = JtJ + a, g + b, c + cc
        c[~(Tb[:, 2, 3] > 0) | ~np.isfinite(c)] = np.inf
        return JtJ, g, c

    JtJ, g, cost = evaluate(T, q, cfg.max_iters > 0)
    lam = np.full(nB, cfg.lam0)
    active = np.isfinite(cost)
    for _ in range(cfg.max_iters):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        d = np.maximum(np.einsum("bii->bi", JtJ[idx]), 1e-12)
        A = JtJ[idx] + lam[idx, None, None] * (d[:, :, None] * np.eye(9))
        dx = -np.linalg.solve(A + 1e-15 * np.eye(9), g[idx][..., None])[..., 0]
        Tn, qn = _apply_np(T[idx], q[idx], dx, lim)
        Jn, gn, cn = evaluate(Tn, qn, True)
        ok = cn < cost[idx]
        acc = idx[ok]
        rel = (cost[acc] - cn[ok]) / np.maximum(cost[acc], 1e-30)
        T[acc], q[acc], JtJ[acc], g[acc], cost[acc] = Tn[ok], qn[ok], Jn[ok], gn[ok], cn[ok]
        lam[acc] = np.maximum(lam[acc] / 3, 1e-7)
        lam[idx[~ok]] *= 10
        active[acc[rel < cfg.tol]] = False
        active[idx[~ok][lam[idx[~ok]] > 1e4]] = False
    return T, q, cost
