"""Frame-by-frame tracking: coarse estimate on the first frame (and after a loss), then warm-started
refinement (constant-velocity prediction + temporal prior) on each frame.

Every frame gets a status: ``tracked``, ``reinitialised``, ``lost`` (refinement and re-initialisation
both failed the quality check) or ``no_mask`` (no usable mask: nothing is estimated, the row is NaN).
Rows are written to ``kinematics.csv`` as they are produced; a rerun with ``resume=True`` continues
after the last complete row.
"""
from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .camera import Camera
from .coarse import CoarseConfig, coarse_estimate, jaw_scan, joint_recheck
from .crop import distal_window, make_observation, make_views
from .geometry import rotation_angle, rotvec_from_matrix, rotvec_to_matrix
from .joints import q_model_to_dvrk, roll_twin
from .masks import fill_small_holes
from .objective import hard_iou
from .refine import LMConfig, RefineConfig, RefineError, refine, refine_lm
from .smooth import SD_COLS, information_sd, view_information
from .table import STATUSES, KinematicsTable, TableWriter, read_csv, truncate_incomplete
from .videoread import image_of


OFFSET_PRIOR = 0.1     # the per-frame LMs' mask-offset prior (see TrackConfig.lm)


@dataclass
class TrackConfig:
    report_sd: bool = True             # each row's standard deviations (smooth.information_sd: wrist pitch, yaw, jaw
                                       # in rad, tool tip in m) from its fit's Gauss-Newton information, in the
                                       # table's columns pitch_sd ... tip_sd: where the silhouette stops telling a joint
    information_offset: float | None = OFFSET_PRIOR   # that information (and the "information" smoother's) with the
                                       # mask's uniform dilation / erosion eliminated as the per-frame LMs do
                                       # (smooth.view_information; None: the plain Gauss-Newton information)
    crop_size: int = 128               # distal crop (wrist, jaws)
    full_size: int = 64                # whole-mask crop (shaft axis)
    min_iou: float = 0.8               # hard IoU in the distal crop; below: re-initialise (coarse)
    max_cost: float = 0.003            # fit cost above which a frame is suspect while the video has no tracked
                                       # frames yet (a wrong basin fits the silhouette but not the details): the
                                       # coarse estimator is tried
    recheck_every: int = 15            # ... at most this often, and its answer kept only if it fits better;
    recheck_max: int = 240             # each re-check the track survives doubles that gap, up to this
                                       # (a noisy video is suspect all along; a re-initialisation resets it)
    confirm_after: tuple = (3, 9)      # a re-initialisation costing more than max_cost (a wrong basin the first
                                       # frame's search settled in, whose cost then sets what the video "usually"
                                       # costs) is searched again this many frames after it, while the track
                                       # still costs more than max_cost; kept where it fits better (() : off)
    confirm_misses: int = 4            # ... until this many of those searches in a video found nothing better
    suspect_factor: float = 2.0        # after that: above this x the recent tracked frames' median cost (what
                                       # this video's fits cost: clean masks 1e-5, noisy 2e-3), so that a fit
                                       # drifting into a wrong basin on a clean video is caught early
    lost_factor: float = 4.0           # a cost above lost_factor x the suspect threshold is re-checked on every
                                       # frame; a re-initialisation costing more than lost_factor x max_cost, or
                                       # more than lost_factor x the recent tracked frames' median cost, is "lost"
    recent_floor: float = 5e-4         # ... that median taken as at least this
    lost_backoff_after: int = 3        # this many coarse searches in a row that found no tool ("lost": a wrong
    lost_backoff_max: int = 15         # tool model, masks of something else) and the next frames are reported
                                       # lost without one: 1, 2, 4, ... up to lost_backoff_max frames between
                                       # searches, until a frame tracks again (0: a search on every frame)
    joint_recheck_every: int = 10      # frames between wrist / jaw searches at the tracked pose (0: never);
    joint_recheck_max: int = 80        # ... each search the track survives doubles that gap, up to this (a
                                       # re-initialisation or a search that wins resets it)
    joint_gain: float = 0.9            # ... whose answer is kept when its cost is below joint_gain x the track's
    joint_rise: float = 3.0            # on a clean video, a tracked fit costing more than this x the recent tracked
    joint_rise_gap: int = 10           # frames' median cost also runs that search, at most every joint_rise_gap frames
    jaw_scan: bool = True              # ... and on a clean video the search also scans each jaw alone (coarse.jaw_scan;
                                       # with the exact mesh in "exact" mode)
    regain_checks: int = 3             # a jaw the view hid (a tracked row's jaw_sd, smooth.information_sd, over blind_deg)
    blind_deg: float = 45.0            # that shows again (a later row's under seen_deg, within regain_window frames) runs
    seen_deg: float = 15.0             # the wrist / jaw search with the jaw scan on the next regain_checks frames, until
    regain_window: int = 30            # one's answer is kept: the hidden jaw did not follow the truth, and the scheduled
                                       # searches, their gap doubled, miss the frames where it shows (dvrk_model tissue
                                       # lift seed 5, noisy masks: jaw_1 hidden 45 deg while the truth went 57 -> 17 deg,
                                       # shown again from frame 39, the truth's basin 0.57-0.66 x the track's cost from
                                       # frame 42; within 0.35 -> 0.53; 0: off)
    joint_rise_noisy: float = 1.5      # on a noisy video, a tracked fit costing more than this x the recent median, but not
    joint_rise_gap_noisy: int = 10     # suspect (a bad mask's frame: the suspect rule's), runs the same search with the jaw
                                       # scan, at most every joint_rise_gap_noisy frames (0: off); a winning answer is not
    joint_rise_defer: bool = True      # that frame's fit but a second start of the next frame, kept where it fits that frame
                                       # better (one noisy frame's cost is a weak cue; False: it replaces the fit, as on a
                                       # clean video: on a 300-frame noisy built-in video a wrong jaw then stuck, 0.96 -> 0.49)
    joint_rise_confirm: int = 2        # ... and where that answer jumps from the track (jump_* below), only after its fit
                                       # has won this many frames in a row: until then each frame keeps the track's fit and
                                       # the answer's fit there is the next frame's second start (1: the first win is kept;
                                       # built-in tissue lift seed 3, 300 noisy frames: a jaw_2 63 deg off won frames 190
                                       # and 191's masks, 0.70 x and 0.79 x, lost 192's, 1.7 x, and stuck: 0.62 -> 0.97)
    clean_cost: float = 5e-4           # clean video: the recent tracked frames' median cost is under this (exact masks
                                       # cost 3e-5 - 2e-4 through the mesh; a noisy mask's jaw is too weak a cue)
    twin_frames: int = 10              # after a re-initialisation the 180-degree roll twin is tracked beside it
                                       # for this many frames and the lower summed cost wins (0: off); those rows
                                       # are written when it is decided
    twin_gain: float = 0.9             # ... the twin replaces the track when its summed cost is below twin_gain x the track's
    twin_usual_factor: float = 1.5     # ... and its mean cost at most this x the recent tracked frames' median, or x the
                                       # track's own mean over the window where that is more (a noisy stretch costs both
                                       # more: dvrk_model needle pickup seed 4, noisy masks, twin 1.03x the track, 1.04x the
                                       # cap: the window went undecided and the whole video stayed the twin)
    twin_polish_iters: int = 15        # ... and only when, both refined to convergence (this many LM iterations)
                                       # on twin_check_frames of those frames, the twin still fits them better in
                                       # sum (0: no check) ...
    twin_check_frames: int = 10        # ... the first, the last and evenly between (one frame's model error can
                                       # favour the twin of an exact mask: dvrk replay frame 10, 8 % lower; with
                                       # noisy masks each frame's evidence is weak: 10, every frame of the window)
    twin_rgb: bool = True              # ... and, where those frames' colour is known, the two decided by the silhouette
                                       # and the colour together (twin_colour_error: the shading of the wrist's one-sided
                                       # parts, which a noisy mask's silhouette cannot show; see _twin_replaces)
    twin_rgb_size: int = 256           # ... the distal crop that compares the colour, px
    twin_evidence_clip: float = 0.1    # ... each frame's log ratio (per cue) clipped to +- this
    twin_margin: float = 0.3           # ... a colour comparison's evidence within +- this waits: both followed
    twin_max_frames: int = 30          # ... twin_frames more, up to this many frames (then its sign decides)
    twin_cross: bool = True            # ... each side's best of its own converged state and the roll twin of the other
                                       # side's (each start can settle in a worse local minimum of its own roll)
    twin_tie: float = 1.15             # a re-initialisation's 180-degree roll twin nearer the last state is
                                       # taken when it costs at most twin_tie x as much (the silhouettes are near twins)
    rot_prior: float = 20.0            # the per-frame LMs hold the shaft rotation near its start, weighted by this x
                                       # the recent tracked frames' median cost per rad^2 (over the frames since
                                       # that start): a noisy mask's fit wanders along what its silhouette barely
                                       # shows (inclination against wrist pitch, roll against yaw), an exact one's
                                       # costs ~1e-5 and is barely held (0: off) ...
    q_prior: float = 5.0               # ... and the joints' prior (the LMs' w_prior_q) at least this x that cost
    rot_prior_after: int = 10          # ... from this many frames after a re-initialisation on (a fresh start may sit
                                       # on a near tie of the silhouette, which the next frames' motion breaks;
                                       # a suspect fit meanwhile is also fitted held, and the lower cost wins)
    backfill: int = 10                 # once this many frames after a re-initialisation have tracked, those frames are
                                       # fitted again backward from the last (each from the one after it, with its
                                       # velocity), and a row is replaced where that fit costs at most backfill_tie x its
                                       # own: a fresh start may sit on a near tie of the silhouette (shaft inclination
                                       # against wrist pitch) that the later motion broke (0: off)
    backfill_tie: float = 1.1
    backward_pass: bool = False        # after the last frame, the video is tracked again from its end to its start
                                       # (track_backward, from the last estimate), and each frame keeps the backward
                                       # fit where it costs under backward_tie x the forward one's and is not its roll
                                       # twin (merge_passes): a stretch that followed a wrong basin until a later
                                       # search found the right one is fitted again from that side (`track
                                       # --two-pass`).  Noisy 60-frame bench rows, seeds 1-8, mean within 5 mm / 5 deg
                                       # raw (smoothed): dvrk_model 0.831 -> 0.870 (0.867 -> 0.917), built-in 0.899 ->
                                       # 0.914 (0.914 -> 0.927); 1200-frame noisy dvrk_model videos 0.700 -> 0.782
                                       # (0.727 -> 0.830) and 0.874 -> 0.912 (0.892 -> 0.936), at 0.5-0.6x the fps
    backward_tie: float = 1.05
    backward_midpoint: float = 1.05    # ... and where both passes fit a frame (not roll twins), the state halfway between
                                       # them (rotation on the geodesic, the position and joints averaged) replaces the
                                       # merged row where it costs at most this x the better pass's (the two sit on the
                                       # sides of a near tie; midpoint_rows; 0: off).  Noisy bench rows, seeds 1-8:
                                       # dvrk_model 0.870 -> 0.887 raw, built-in 0.914 -> 0.918 (smoothed 0.927 -> 0.936)
    second_start: bool = True          # a frame right after a suspect one also starts from the good state before it
    gap_grace: int = 1                 # a suspect (not far off) fit right after up to this many frames without a
                                       # mask, and a good frame before them, waits for the next frame before the
                                       # coarse search like one right after a good frame (0: never)
    gap_bridge: int = 3                # a frame after up to this many frames without a mask starts from the constant-
                                       # velocity prediction over the gap (and, "exact" mode, the search state), not
                                       # from the last state unmoved (0: never; the 1200-frame dvrk_model video: 3 of
                                       # its 12 coarse searches followed a one-frame gap, whose unmoved start fit badly)
    noisy_jaw_lines: int = 1           # noisy video: the wrist / jaw search refines the best of this many of the jaw
                                       # scan's lines (each jaw alone), best first (2: both jaws'; a clean video: all).
                                       # 2 gained on the 1200-frame noisy dvrk_model videos (seed 3 69.9 -> 72.2 %
                                       # within, seed 5 86.1 -> 86.3 %) and lost on two of the 64 noisy 60-frame bench
                                       # rows (dvrk_model random seed 6 0.77 -> 0.72, built-in random seed 2 ADE
                                       # 1.46 -> 1.79 mm); 0: no line refined
    joint_iters: int = 10              # "exact" mode, clean video: the wrist / jaw search's answers are refined this
                                       # many mesh LM iterations (to deep_tol), and so is the tracked fit they are
                                       # compared with (0: the frame's own exact_lm): a jaw that was stuck needs the shaft's pose
                                       # to follow it, more than a frame's few iterations (dvrk_model tissue lift
                                       # seed 6, exact masks: a stuck jaw's right value cost 2.1e-4 after 3
                                       # iterations, 9.5e-5 after 30, the track 4.4e-4 / 3.6e-4)
    deep_iters: int = 30               # "exact" mode: a suspect fit is first refined further from where it ended (the
    deep_tol: float = 1e-4             # mesh on both crops, this many LM iterations to this tolerance) and kept, without
                                       # the coarse search, where that brings it under the suspect threshold: 4 of the 5
                                       # searches after the first frame of the 1200-frame dvrk_model seed-5 video found
                                       # the track's own state better converged (0: off; the "hybrid" mode measured no
                                       # gain: built-in bench seeds 1-4, re-initialisations 18 -> 17)
    noisy_jump_gain: float = 0.8       # on a noisy video the scheduled wrist / jaw search's answer (the track's cost did not
                                       # rise) that jumps from the track (jump_* below) is kept only where it costs under this
                                       # x the track's, and not on a suspect frame: a hidden jaw's swing fits one mask's
                                       # noise (built-in tissue lift seed 3: 0.89 x, a jaw 69 deg off kept for 30 frames), a
                                       # drifted track's way back fits far better (0.60 x; 0: no such rule)
    jump_deg: float = 20.0             # a re-initialisation right after a tracked frame that moves the shaft by more
    jump_joint_deg: float = 30.0       # than this, a joint (dVRK values) by more than this or the tip by more than
    jump_mm: float = 10.0              # this, and fits worse than a suspect frame, is "lost" (the next frame starts
                                       # from the track again): one bad mask is likelier than that jump (jump_deg 0: off)
    q_velocity: float = 0.8            # on a clean video (clean_cost) the joints' constant-velocity prediction, this x their
                                       # last frame-to-frame step (a hidden jaw keeps moving; noisy fits' steps are noise)
    read_ahead: int = 4                # frames decoded, and their masks read, prepared and cropped, by a background
                                       # thread up to this many frames ahead of the fits (0: one after another)
    min_mask_px: int = 30
    fill_holes: float = 0.01           # enclosed mask holes up to this fraction of its area are filled (0: off)
    use_rgb: bool = True
    method: str = "lm"                 # per-frame refinement: "lm" (Levenberg-Marquardt) or "adam"
    lm: LMConfig = field(default_factory=lambda: LMConfig(max_iters=3, w_prior_q=0.01, tol=1e-2, offset_prior=OFFSET_PRIOR))
                                       # joints held where unseen; a step that gains under 1 % ends the LM; every
                                       # per-frame LM treats the mask's uniform dilation / erosion as a nuisance
                                       # (LMConfig.offset_prior; None: off): a 1-px boundary bias otherwise moves
                                       # the tool in depth and opens or closes a hidden jaw
    # with an exact (fine) renderer, how each frame is refined ("auto": "hybrid" when the search model
    # matches the exact one to ``agreement_min`` silhouette IoU, as the built-in tool's cones do, else "exact"):
    #   hybrid: ``lm`` through the search renderer (its soft edges: a wide basin), then ``fine_lm``
    #           through the fine one on the distal crop;
    #   exact:  ``exact_lm`` through the fine renderer on both crops (a search model with model error
    #           would pull every frame toward its own biased optimum).
    # The last fine LM gives the reported and compared cost (joint re-checks and re-initialisations end with it too).
    fine_mode: str = "auto"
    agreement_min: float = 0.97
    exact_search_crops: str = "full"   # "exact" mode: the crops the search renderer's LM fits ("full": the whole-mask
                                       # crop alone, the shaft's motion, as the cones' wrist is not the meshes'; "both")
    exact_prediction: str = "suspect"  # "exact" mode: when the plain prediction is also a start ("always": scored
                                       # beside the search's start by the mesh, the cheaper wins; "suspect": fitted
                                       # only where the fit from the search's start ends suspect, the lower cost wins)
    fine_lm: LMConfig = field(default_factory=lambda: LMConfig(max_iters=1, w_prior_q=0.01, offset_prior=OFFSET_PRIOR))
    exact_lm: LMConfig = field(default_factory=lambda: LMConfig(max_iters=3, w_prior_q=0.01, tol=1e-2,
                                                                 offset_prior=OFFSET_PRIOR))
    refine: RefineConfig = field(default_factory=lambda: RefineConfig(
        max_iters=10, lr_rot=0.006, lr_trans=3e-4, lr_depth=6e-4, lr_joint=0.01, lr_decay=0.85))
    coarse: CoarseConfig = field(default_factory=CoarseConfig)

    def check(self):
        """ValueError naming the first option out of its range or not one of its choices (``track_frames``
        checks before the first frame; ``surgipose track --config`` when it reads the file)."""
        if self.method not in ("lm", "adam"):
            raise ValueError(f"unknown method '{self.method}' (lm | adam)")
        if self.fine_mode not in ("auto", "hybrid", "exact"):
            raise ValueError(f"unknown fine_mode '{self.fine_mode}' (auto | hybrid | exact)")
        _check_exact(self)
        if self.backward_tie <= 0:
            raise ValueError(f"backward_tie must be > 0 (got {self.backward_tie})")
        if not self.backward_midpoint >= 0:
            raise ValueError(f"backward_midpoint must be >= 0 (0: off; got {self.backward_midpoint})")
        if self.backward_pass and self.needs_rgb:
            raise ValueError("backward_pass tracks the masks without the video's colour: it needs the silhouette "
                             "LM (method: lm, no colour terms)")
        for name in ("noisy_jaw_lines", "twin_margin", "twin_max_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (got {getattr(self, name)})")
        for name in ("crop_size", "full_size", "twin_rgb_size"):
            if getattr(self, name) < 8:
                raise ValueError(f"{name} must be >= 8 px (got {getattr(self, name)})")

    @property
    def needs_rgb(self) -> bool:
        """Whether any step reads the colour frame (the default fits silhouettes only, so a caller can
        skip converting and undistorting every video frame)."""
        return self.use_rgb and (self.method != "lm" or self.coarse.score_rgb or self.coarse.mode == "paper"
                                 or any(c.uses_rgb for c in (self.lm, self.fine_lm, self.exact_lm)))


QUALITY_COLS = ["status", "loss", "iou", "iterations", "ms", *SD_COLS]


def track_frames(renderer, model, camera: Camera, frames, masks, out_csv, cfg: TrackConfig | None = None,
                 resume: bool = False, progress=None, initial=None, fine=None, information: dict | None = None,
                 reverse_from: int | None = None, follows: tuple | None = None):
    """``frames``: iterable of (index, rgb or None, time_s); ``masks``: callable index -> bool mask or None.
    Returns a summary dict; rows are appended to ``out_csv`` as they are produced.

    ``information`` (optional dict): filled with frame index -> (H (9, 9), cost), each written row's
    Gauss-Newton information for the ``"information"`` smoother, from the crops the tracker made of
    that frame's mask (what :func:`tracked_information` computes from the table afterwards, without
    reading and cropping every mask again; timed as the stage "information").

    ``fine`` (optional), e.g. the exact-mesh renderer: every estimate (tracked, joint re-check, coarse)
    ends with an LM through it, and its cost is the one reported and compared (``TrackConfig.fine_mode``).
    The search renderer (``renderer``) scores hypotheses and, where it is exact enough, gives the
    per-frame LM the wide basin of its soft edges.

    ``reverse_from`` (:func:`track_backward`): ``frames`` come in descending order, none after this frame.
    Inside, frame ``f`` is tracked as position ``reverse_from - f`` (every "frames since" counts forward);
    the rows, ``information`` and a resume use the frames' own numbers.

    ``follows`` (frame, costs): ``initial`` is that frame's tracked state (the frame before the first
    of ``frames`` in tracking order) and ``costs`` its track's last fit costs: the first frame continues
    that track (its priors and search schedule) instead of starting afresh."""
    cfg = cfg or TrackConfig()
    cfg.check()                          # before the first frame's search, not on the frame after it
    own = lambda k: k                    # a position of the loop -> the frame's own number (and back)
    if reverse_from is not None:
        own = lambda k, r0=int(reverse_from): r0 - k
        frames = ((own(i), rgb, t) for i, rgb, t in frames)
        masks = (lambda m: lambda k: m(own(k)))(masks)
    mode = refine_mode(renderer, fine, model, cfg)
    out_csv = Path(out_csv)
    done, prev = set(), initial   # initial: optional (T_camera_shaft, q) to warm-start the first frame
    resumed = None
    if resume and out_csv.is_file():
        truncate_incomplete(out_csv)
        old = read_csv(out_csv)
        done = set(own(int(f)) for f in old.frame)
        resumed = _resumed_track(old, own, cfg)
        if resumed is not None:
            prev = resumed["prev"]
    writer = TableWriter(out_csv, QUALITY_COLS, append=resume)
    stats = {s: 0 for s in STATUSES}
    times, iters = [], []
    stage = {k: 0.0 for k in ("decode", "mask", "crop", "read_wait", "optimise", "joint_check", "coarse", "write")}
    if information is not None or cfg.report_sd:
        stage["information"] = 0.0
    final = fine if mode is not None else renderer      # the renderer of every frame's last fit
    vel = None
    prev_ok = None       # frame index of ``prev``
    search = None        # "exact" mode: the search model's own state at prev_ok
    recent = []          # costs of the last tracked frames (what this video's fits usually cost)
    last_coarse = last_joint = last_init = -10**9
    if follows is not None and prev is initial and initial is not None:
        # (not after a resume that found rows: it follows its own last row)
        prev_ok = last_joint = last_coarse = own(int(follows[0]))
        recent = [float(c) for c in follows[1]][-15:]
    confirm_at = set()   # frames where a costly re-initialisation is searched again (TrackConfig.confirm_after)
    recheck_gap = cfg.recheck_every
    joint_gap = cfg.joint_recheck_every
    was_suspect = False  # the last frame's fit was suspect (the next one is not excused)
    good = None          # (frame, state) of the last fit that was not suspect
    twin = None          # the 180-degree roll twin followed beside a fresh re-initialisation
    pending = []         # rows held back until that is decided
    deferred = None      # (frame, state, wins): a noisy video's search answer, the next frame's second start,
                         # and the frames its fit has won so far (TrackConfig.joint_rise_confirm)
    back = None          # frames since a fresh re-initialisation, fitted again backward (TrackConfig.backfill)
    lost_run = 0         # coarse searches in a row that ended "lost" (TrackConfig.lost_backoff_after)
    search_at = 0        # ... and the first frame the next one may run on
    unsearched = 0       # frames reported lost without a search (that back-off)
    blind_at = None      # the last tracked frame whose jaw the view hid (TrackConfig.regain_checks) ...
    regain = 0           # ... and the frames left that search the wrist / jaws now that it shows
    if resumed is not None:
        # a resume continues its table's last row's track, as far as the table tells: what the video's fits
        # cost, the motion, the search schedules' last frames, a jaw the view hid (not: the search model's
        # state, the schedules' gaps, a roll-twin window the interruption cut short)
        prev_ok = last_joint = last_coarse = resumed["prev_ok"]
        recent, vel, blind_at, regain = resumed["recent"], resumed["vel"], resumed["blind_at"], resumed["regain"]
        last_init = resumed["last_init"] if resumed["last_init"] is not None else last_init

    def prepare(item):
        """A frame's usable mask and its silhouette crops (None for a frame done before a resume), with the
        seconds each took."""
        if item[0] in done:
            return None, None, 0.0, 0.0
        t0 = time.perf_counter()
        m = usable_mask(masks(item[0]), cfg)
        t1 = time.perf_counter()
        fv = make_views(camera, m, None, cfg.crop_size, cfg.full_size) if m is not None and not cfg.needs_rgb else None
        return m, fv, t1 - t0, time.perf_counter() - t1

    it = read_ahead(frames, prepare, cfg.read_ahead)

    def fit_back(frames_back, last, last_vel):
        """The held rows of ``frames_back`` fitted again backward from ``last`` (:func:`_backfill`), with the
        priors of this video's recent fits."""
        _backfill(renderer, model, camera, frames_back, pending, last, last_vel, cfg, stage, fine, mode,
                  _held(cfg, float(np.median(recent))) if recent else cfg)

    def row_information(r):
        """A row's information and cost at its state: its last fit's where that computed it (``r["_known"]``), else
        computed (:func:`surgipose.smooth.view_information`, the same)."""
        key = _state_key(*r["_state"])
        Hc = r["_known"].get(key)
        if Hc is None:
            Hc = r["_known"][key] = view_information(final, *r["_state"], *r["_views"][:2], cfg.exact_lm.render.sigma_px,
                                                     cfg.exact_lm.render.depth_tau, cfg.information_offset)
            stage["n_information_computed"] = stage.get("n_information_computed", 0) + 1
        return Hc

    def flush():
        """Write the held rows, with their information's standard deviations (and keep the information)."""
        nonlocal pending
        if information is not None or cfg.report_sd:
            ti = time.perf_counter()
            for r in pending:
                if r.get("_state") is not None and r["_views"] is not None:
                    Hc = row_information(r)
                    if information is not None:
                        information[own(r["frame"])] = Hc
                    if cfg.report_sd:
                        r.update(zip(SD_COLS, information_sd(model, *r["_state"], *Hc)))
            stage["information"] += time.perf_counter() - ti
        tw = time.perf_counter()
        for r in pending:
            writer.write_row(dict(r, frame=own(r["frame"])))
        pending = []
        stage["write"] += time.perf_counter() - tw

    try:
        while True:
            tw0 = time.perf_counter()
            try:
                (idx, rgb, t_s), (m, fv, t_mask, t_crop), t_dec = next(it)
            except StopIteration:
                break
            # with read_ahead, decode / mask / crop are the background thread's seconds (beside the fits'),
            # read_wait what the fits waited for them
            if cfg.read_ahead > 0:
                stage["read_wait"] += time.perf_counter() - tw0
            stage["decode"] += t_dec
            stage["mask"] += t_mask
            stage["crop"] += t_crop
            if idx in done:
                continue
            t0 = time.perf_counter() - t_mask - t_crop      # the row's ms: its mask and crops, and its fits
            img = image_of(rgb) if cfg.needs_rgb else None      # the colour the fits use (else not converted)
            # (not written) the frame's mask and colour, for the roll twin's colour check (TrackConfig.twin_rgb)
            row = {"frame": idx, "time_s": t_s, "_mask": m, "_rgb": rgb, "_known": {}}
            # fv: this frame's crops, made once (silhouette fits; the colour crop is per call)
            if m is None:
                status, T, q, loss, iou, nit = "no_mask", None, None, np.nan, np.nan, 0
                # (the velocity and search state stay: the next frame may bridge the gap, TrackConfig.gap_bridge)
                was_suspect = False
                if twin is not None:
                    twin["gap"] = True
            elif idx < search_at:
                # the last searches found no tool in this video's masks: none on this frame (each costs seconds)
                status, T, q, loss, iou, nit = "lost", None, None, np.nan, np.nan, 0
                vel = search = twin = back = None
                was_suspect = False
                unsearched += 1
            else:
                allow = idx - last_coarse >= recheck_gap
                jc = cfg.joint_recheck_every > 0 and idx - last_joint >= joint_gap
                regained = regain > 0 and cfg.method == "lm"
                jc = jc or regained
                # a clean video (its recent fits cost under clean_cost): the joints' velocity predicts their
                # start, and a fit costing far more than the recent ones is searched for a stuck joint, the
                # jaws scanned one by one (on noisy masks a joint's step and a jaw's cost are too weak a cue)
                med = float(np.median(recent)) if recent else None      # what this video's fits cost
                clean = med is not None and med < cfg.clean_cost
                rise = (cfg.joint_rise * med if cfg.joint_rise > 0 and clean
                        and idx - last_joint >= cfg.joint_rise_gap else None)
                # on a noisy video a smaller rise (a jaw lagging as it opens or closes; not a bad mask, which
                # costs more and is left to the suspect rule) runs the search too
                noisy_rise = (med is not None and not clean and cfg.joint_rise_noisy > 0
                              and idx - last_joint >= cfg.joint_rise_gap_noisy)
                if noisy_rise:
                    rise = cfg.joint_rise_noisy * med
                defer = {} if noisy_rise and cfg.joint_rise_defer else None
                checks0 = stage.get("n_joint_checks", 0)
                kept0 = stage.get("n_joint_kept", 0)
                consecutive = prev is not None and prev_ok == idx - 1
                # the frames since prev_ok all had no mask (vel, search: still those of prev_ok): bridged
                bridge = (not consecutive and vel is not None and prev_ok is not None
                          and idx - prev_ok <= 1 + cfg.gap_bridge)
                # a noisy video's search answer at the frame before: this frame's second start
                answer = deferred[1] if deferred is not None and deferred[0] == idx - 1 and consecutive else None
                wins = deferred[2] if answer is not None else 0
                # a jumping answer's win short of joint_rise_confirm: held (its fit is the next frame's start)
                hold = {} if answer is not None and wins + 1 < cfg.joint_rise_confirm else None
                usual = max(med, cfg.recent_floor) if recent else None
                suspect = _suspect(cfg, usual)
                held = (_held(cfg, med / max(idx - prev_ok, 1))
                        if recent and prev_ok is not None else cfg)
                waiting = idx - last_init <= cfg.rot_prior_after       # the priors wait after a fresh start
                cfg_f = cfg if waiting else held
                before = prev if consecutive else None       # the state this frame follows (for a re-acquisition)
                vel_f = _scaled_vel(vel, idx - prev_ok) if bridge else vel if consecutive else None
                search_f = search if consecutive or bridge else None
                status, T, q, loss, iou, nit, ran, search_new = _one(
                    renderer, model, camera, m, img, prev, vel_f, cfg_f, allow, stage, jc, fine,
                    mode, search_f, usual, glitch_ok=consecutive and not was_suspect,
                    jump_guard=consecutive,
                    suspect_ok=(prev is not None and prev_ok is not None and 1 < idx - prev_ok <= 1 + cfg.gap_grace
                                and not was_suspect),
                    alt=(answer if answer is not None else
                         good[1] if (cfg.second_start and was_suspect and good is not None and idx - good[0] == 2) else None),
                    alt_gain=cfg.joint_gain if answer is not None else 1.0, alt_moves=answer is not None,
                    views=fv, rise_cost=rise, jaws=(clean or noisy_rise or regained) and cfg.jaw_scan, predict_q=clean,
                    defer=defer, rise_cap=suspect if noisy_rise else None, noisy=med is not None and not clean,
                    confirm=consecutive and idx in confirm_at, alt_hold=hold, known=row["_known"])
                deferred = ((idx, hold["state"], wins + 1) if hold and "state" in hold
                            else (idx, defer["state"], 0) if defer and "state" in defer else None)
                if cfg.method == "lm" and waiting and held is not cfg and status == "tracked" and not ran and loss > suspect:
                    # a suspect fit while the priors wait: the held fit from the same start, where it
                    # explains the frame better (the free fit wandered along a near tie)
                    h = _one(renderer, model, camera, m, img, prev, vel_f, held, False, stage,
                             False, fine, mode, search_f, None, no_coarse=True, views=fv,
                             predict_q=clean)
                    if h[0] == "tracked" and h[3] < loss:
                        status, T, q, loss, iou, nit, search_new = *h[:5], nit + h[5], h[7]
                # one suspect frame after a good one (a bad mask, most often) is reported as it is and
                # the coarse search waits for the next; one far worse than that is no state to start from
                was_suspect = status == "tracked" and not ran and loss > suspect
                if T is not None and status in ("tracked", "reinitialised") and not was_suspect:
                    good = (idx, (T, q))
                glitch = was_suspect and loss > cfg.lost_factor * suspect
                if not glitch:
                    search = search_new
                if status == "tracked" and not glitch:
                    recent = (recent + [loss])[-15:]
                if regained:
                    stage["n_regain_checks"] = stage.get("n_regain_checks", 0) + 1
                    won = ran or stage.get("n_joint_kept", 0) > kept0
                    stage["n_regain_kept"] = stage.get("n_regain_kept", 0) + int(won)
                    regain = 0 if won else regain - 1
                if jc or ran or stage.get("n_joint_checks", 0) > checks0:
                    last_joint = idx
                    joint_gap = (cfg.joint_recheck_every if ran or stage.get("n_joint_kept", 0) > kept0
                                 else min(2 * joint_gap, max(cfg.joint_recheck_max, cfg.joint_recheck_every)))
                if status == "reinitialised":
                    last_init = idx
                    # (no longer once confirm_misses searches found nothing better: a video whose fits all cost
                    # that much, real masks of a mismatched model, does not pay for them again and again)
                    misses = stage.get("n_confirm", 0) - stage.get("n_confirm_kept", 0)
                    costly = loss > cfg.max_cost and misses < cfg.confirm_misses
                    confirm_at = {idx + d for d in cfg.confirm_after} if costly else set()
                if ran and status == "lost" and cfg.lost_backoff_after > 0:
                    lost_run += 1
                    k = lost_run - cfg.lost_backoff_after
                    if k >= 0:
                        search_at = idx + 1 + min(2 ** k, max(cfg.lost_backoff_max, 1))
                elif status in ("tracked", "reinitialised"):
                    lost_run = 0
                if ran:
                    last_coarse = idx
                    recheck_gap = (min(2 * recheck_gap, cfg.recheck_max) if status == "tracked"
                                   else cfg.recheck_every)
                # constant velocity only between consecutive tracked frames or across a bridged mask gap (its
                # mean step); never across a re-initialisation, where the difference is a jump, not motion
                vel = None
                if status == "tracked" and not glitch and prev is not None and (consecutive or bridge):
                    vel = (T, prev[0], q, prev[1])
                    if bridge:
                        vel = _scaled_vel(vel, 1.0 / (idx - prev_ok))
                if T is not None and status != "lost" and not glitch:
                    prev = (T, q)
                    prev_ok = idx
                if twin is not None and status == "tracked":
                    # the twin follows its own track through the same frame (no coarse fallback; also
                    # where the coarse estimator was tried and the track stood)
                    tw = _one(renderer, model, camera, m, img, twin["prev"],
                              twin["vel"] if not twin["gap"] else None, cfg_f, False, stage, False, fine, mode,
                              twin["search"] if not twin["gap"] else None, None, no_coarse=True, views=fv,
                              predict_q=clean)
                    twin["gap"] = False
                    if tw[0] != "tracked":
                        twin = None              # the twin does not even track: the track stands
                    else:
                        twin["vel"] = (tw[1], twin["prev"][0], tw[2], twin["prev"][1])
                        twin["prev"], twin["search"] = (tw[1], tw[2]), tw[7]
                        twin["cost"] += tw[3]
                        twin["main"] += loss
                        twin["rows"].append((len(pending), tw))
                elif twin is not None and status != "no_mask":
                    twin = None                  # lost, or re-initialised again: it starts over
                if back is not None:
                    if status == "tracked" and not glitch:
                        back.append((len(pending), idx, m))
                    elif status != "tracked":
                        if (status == "reinitialised" and T is not None and back[-1][1] == idx - 1
                                and cfg.method == "lm"):
                            # re-initialised again right after frames that tracked: they followed the basin
                            # this search left, and are fitted again backward from its state
                            fit_back(back + [(len(pending), idx, m)], (T, q), None)
                        back = None              # lost, or re-initialised again: it starts over
                if status == "reinitialised" and cfg.backfill > 0 and cfg.method == "lm" and T is not None:
                    back = [(len(pending), idx, m)]
                if (status == "reinitialised" and cfg.twin_frames > 0 and T is not None
                        and (before is None or _jumps(model, before, (T, q), cfg))):
                    # (a re-initialisation that lands beside the frame before's state re-acquires that track:
                    # it picked its roll twin by that continuity, which the tracked costs would only re-toss)
                    twin = _start_twin(renderer, model, camera, m, T, q, cfg, fine, mode, views=fv)
                    if twin is not None:
                        first = twin.pop("first")
                        twin["rows"].append((len(pending), ("reinitialised", *first)))
                        twin["cost"], twin["main"] = first[2], loss
                        twin["usual"] = max(float(np.median(recent)), cfg.recent_floor) if recent else None
                        twin["until"], twin["memo"] = cfg.twin_frames, {}   # decided at this many rows; see _twin_evidence
            if T is None or status == "lost":
                row.update({c: np.nan for c in ("tx", "ty", "tz", "qx", "qy", "qz", "qw", "wrist_pitch", "wrist_yaw",
                                                "jaw", "jaw_1", "jaw_2")})
            else:
                row.update(KinematicsTable.from_states(model, [idx], [t_s], T[None], q[None]).row(0))
                row["_state"] = (T, q)           # (not written) the state, for the information
            row["_views"] = fv
            if cfg.regain_checks > 0 and status == "tracked" and row.get("_state") is not None and fv is not None:
                # (the tracking's own use of the row's information: timed as tracking, "observability")
                ti = time.perf_counter()
                jaw_sd = math.degrees(float(information_sd(model, T, q, *row_information(row))[2]))
                stage["observability"] = stage.get("observability", 0.0) + time.perf_counter() - ti
                blind_at, armed = _regain_rule(blind_at, idx, jaw_sd, cfg)
                if armed:
                    regain = cfg.regain_checks
            ms = 1e3 * (time.perf_counter() - t0)
            row.update(status=status, loss=loss, iou=iou, iterations=nit, ms=ms)
            pending.append(row)
            if twin is not None and len(twin["rows"]) >= twin["until"]:
                usual = twin["usual"]
                well = _twin_tracks_well(twin["cost"], twin["main"], usual, len(twin["rows"]), cfg)
                verdict = well and _twin_replaces(renderer, fine, model, camera,
                                                  _twin_checks(pending, twin["rows"], m, fv, prev, twin["prev"], cfg, rgb),
                                                  cfg, stage, twin["cost"] < cfg.twin_gain * twin["main"],
                                                  len(twin["rows"]) + cfg.twin_frames <= cfg.twin_max_frames,
                                                  twin["memo"])
                if verdict is None:              # too close to call: both followed for twin_frames more
                    twin["until"] = len(twin["rows"]) + cfg.twin_frames
                    stage["n_twin_waits"] = stage.get("n_twin_waits", 0) + 1
                else:
                    if verdict:
                        for k, tw in twin["rows"]:
                            _replace_row(model, pending[k], *tw[1:5])
                        prev, vel, search = twin["prev"], twin["vel"], twin["search"]
                    twin = None
            if twin is None and back is not None and len(back) > cfg.backfill and back[-1][1] == prev_ok:
                fit_back(back, prev, vel)
                back = None
            if twin is None and back is None:
                flush()
            stats[status] += 1
            times.append(ms)
            iters.append(nit)
            if progress is not None:
                progress.update(1)
        flush()                          # undecided twin or backfill at the end: the track's own rows
    finally:
        for r in pending:                # interrupted: what was held is written as it is
            writer.write_row(dict(r, frame=own(r["frame"])))
        writer.close()
    n = int(sum(stats.values()))
    checks = {"run": int(stage.pop("n_joint_checks", 0)), "kept": int(stage.pop("n_joint_kept", 0))}
    backfilled = int(stage.pop("n_backfilled", 0))
    colour_checks = int(stage.pop("n_twin_colour", 0))
    twin_waits = int(stage.pop("n_twin_waits", 0))
    confirms = {"run": int(stage.pop("n_confirm", 0)), "kept": int(stage.pop("n_confirm_kept", 0))}
    predictions = {"run": int(stage.pop("n_prediction_fits", 0)), "kept": int(stage.pop("n_prediction_kept", 0))}
    deep = {"run": int(stage.pop("n_deep_fits", 0)), "kept": int(stage.pop("n_deep_kept", 0))}
    second = {"kept": int(stage.pop("n_alt_kept", 0)), "held": int(stage.pop("n_answer_held", 0))}
    regains = {"run": int(stage.pop("n_regain_checks", 0)), "kept": int(stage.pop("n_regain_kept", 0))}
    computed = int(stage.pop("n_information_computed", 0))
    return {"frames": n, "status_counts": stats, "refine_mode": mode or "search renderer only",
            "ms_per_frame_median": float(np.median(times)) if times else None,
            "iterations_per_frame_mean": float(np.mean(iters)) if iters else None,
            "joint_checks": checks,        # wrist / jaw re-checks run, and how many replaced the track
            "backfilled_rows": backfilled,  # rows after re-initialisations replaced by the backward fit
            "twin_colour_checks": colour_checks,   # roll-twin comparisons made with the frames' colour
            "twin_waits": twin_waits,      # roll-twin windows lengthened, their evidence under TrackConfig.twin_margin
            "confirmations": confirms,     # costly re-initialisations searched again, and the searches kept
            "prediction_fits": predictions,   # "exact" mode: suspect fits fitted again from the plain prediction, and kept
            "deep_fits": deep,             # suspect fits refined further before a coarse search, and those kept
            "second_starts": second,       # second starts' fits kept, and jumping search answers' wins held back
            "regain_checks": regains,      # wrist / jaw searches once a hidden jaw showed again, and those that won
            "information_computed": computed,   # rows whose information was computed (not their last fit's)
            "lost_unsearched": unsearched,  # frames reported lost without a search (TrackConfig.lost_backoff_after)
            "seconds_per_stage": {k: round(v, 4) for k, v in stage.items()},
            "fps_per_stage": {k: (round(n / v, 1) if v > 0 else None) for k, v in stage.items()}}


_END = object()


def refine_mode(renderer, fine, model, cfg: TrackConfig) -> str | None:
    """How :func:`track_frames` uses the fine renderer ``fine``: "hybrid" or "exact" (``cfg.fine_mode``; "auto":
    "hybrid" where the search renderer's silhouettes agree with it, :func:`surgipose.render.mesh.cached_agreement`
    >= ``cfg.agreement_min``), or None (no fine renderer, or not the LM method)."""
    if fine is None or cfg.method != "lm":
        return None
    if cfg.fine_mode != "auto":
        return cfg.fine_mode
    from .render.mesh import cached_agreement

    return "hybrid" if cached_agreement(renderer, fine, model) >= cfg.agreement_min else "exact"


def track_backward(renderer, model, camera: Camera, forward: KinematicsTable, masks, out_csv,
                   cfg: TrackConfig | None = None, resume: bool = False, progress=None, fine=None,
                   information: dict | None = None) -> dict:
    """The frames of ``forward`` (a :func:`track_frames` table) tracked again from its last estimate back to
    its first frame, from that estimate's state (``TrackConfig.backward_pass``).  Rows go to ``out_csv``
    as they are made, in the order tracked (last frame first), with the frames' own numbers; ``resume``,
    ``information`` and the summary are :func:`track_frames`' own.  The masks only: a re-initialisation
    on the way decides its roll twin by the silhouette (:func:`merge_passes` keeps the forward pass's
    roll where the two differ).  The last estimate's own frame is not fitted again (the backward pass
    continues its track: no search on the first frame), nor are the frames after it."""
    cfg = cfg or TrackConfig()
    ok = np.flatnonzero(forward.valid)
    if not len(ok):
        raise ValueError(f"{forward.source or 'table'}: no estimate to track backward from")
    if np.any(np.diff(forward.frame) <= 0):
        raise ValueError(f"{forward.source or 'table'}: rows must be in frame order to be tracked backward")
    last = int(ok[-1])
    st = forward.extras.get("status")
    costs = [float(forward.extras["loss"][k]) for k in ok[-15:] if st is None or st[k] == "tracked"] \
        if "loss" in forward.extras else []
    frames = ((int(forward.frame[k]), None, float(forward.time_s[k])) for k in range(last - 1, -1, -1))
    return track_frames(renderer, model, camera, frames, masks, out_csv, cfg, resume=resume, progress=progress,
                        initial=(forward.T_camera_shaft[last], forward.q[last]), fine=fine,
                        information=information, reverse_from=int(forward.frame[last]),
                        follows=(int(forward.frame[last]), costs))


def merge_passes(forward: KinematicsTable, backward: KinematicsTable, tie: float = 1.05
                 ) -> tuple[KinematicsTable, np.ndarray]:
    """-> (table, taken): ``forward``'s rows, each replaced by ``backward``'s row of its frame (a
    :func:`track_backward` table) where that one costs (``loss``) under ``tie`` x the forward row's (or
    the forward row has no estimate) and is not its 180-degree roll twin (shaft rolls more than 90 deg
    apart: the forward pass decided the twin, with the colour where it had it).  A taken row keeps the
    forward row's status where that one had an estimate (a re-initialisation still starts a smoothing
    segment) and the backward row's where not.  ``taken``: bool per row of the result."""
    at = {int(f): k for k, f in enumerate(backward.frame)}
    T, q, T_tip = forward.T_camera_shaft.copy(), forward.q.copy(), forward.T_camera_tooltip.copy()
    extras = {c: np.array(v, copy=True) for c, v in forward.extras.items()}
    fv, bv = forward.valid, backward.valid
    lf = np.asarray(forward.extras["loss"], dtype=float)
    lb = np.asarray(backward.extras["loss"], dtype=float)
    taken = np.zeros(len(forward), bool)
    for i, f in enumerate(forward.frame):
        k = at.get(int(f))
        if k is None or not bv[k]:
            continue
        if fv[i]:
            if not lb[k] < tie * lf[i]:
                continue
            if _roll_twins(forward.T_camera_shaft[i, :3, :3], backward.T_camera_shaft[k, :3, :3]):
                continue             # the roll twin
        T[i], q[i], T_tip[i], taken[i] = backward.T_camera_shaft[k], backward.q[k], backward.T_camera_tooltip[k], True
        for c in extras:
            if c in backward.extras and not (c == "status" and fv[i]):
                extras[c][i] = backward.extras[c][k]
    return KinematicsTable(forward.frame.copy(), forward.time_s.copy(), T, q, T_tip, extras, forward.source), taken


def _roll_twins(Ra: np.ndarray, Rb: np.ndarray) -> bool:
    """Whether two shaft rotations are each other's 180-degree roll twin (rolls more than 90 deg apart)."""
    R = Ra.T @ Rb
    return bool(abs(np.arctan2(R[1, 0], R[0, 0])) > np.pi / 2)


def midpoint_rows(renderer, model, camera: Camera, forward: KinematicsTable, backward: KinematicsTable,
                  merged: KinematicsTable, masks, cfg: TrackConfig | None = None, information: dict | None = None,
                  known: dict | None = None, mode: str | None = "exact") -> tuple[KinematicsTable, np.ndarray, dict]:
    """``merged`` (:func:`merge_passes`' table of ``forward`` and ``backward``) with each frame that both passes
    fitted, not as roll twins, replaced by the state halfway between the two fits (the shaft rotation halfway
    along the geodesic, its position and the joints averaged) where that state's cost is at most
    ``cfg.backward_midpoint`` x the better fit's: on a noisy mask the two passes come to rest on either side
    of a near tie (a yaw or a hidden jaw the mask barely shows), and halfway is nearer the truth more often
    than either side.  The costs are the Gauss-Newton information's (:func:`surgipose.smooth.view_information`
    on the frame's crops, the mask's offset eliminated), from ``information`` / ``known`` (frame -> (H, cost)
    of the forward / backward rows) where given, else computed.  A replaced row keeps its status; its loss
    and IoU are its last fit's measures (the frame's final LM at 0 iterations, as ``mode``: ``"hybrid"`` the
    distal crop through ``renderer``, else both crops) and its standard deviations its own.
    ``renderer``: the tracker's final one (``fine`` where it had one).  The frames' masks are read and
    cropped ahead by a background thread (``cfg.read_ahead``, :func:`read_ahead`; 0: one after another).
    -> (table, replaced (bool per row), {frame: (H, cost)} of the replaced rows)."""
    cfg = cfg or TrackConfig()
    replaced, info = np.zeros(len(merged), bool), {}
    if not cfg.backward_midpoint > 0:
        return merged, replaced, info
    information, known = information or {}, known or {}
    at = {int(f): k for k, f in enumerate(backward.frame)}
    T, q = merged.T_camera_shaft.copy(), merged.q.copy()
    extras = {c: np.array(v, copy=True) for c, v in merged.extras.items()}
    k_lm, lm = (-1, cfg.fine_lm) if mode == "hybrid" else (0, cfg.exact_lm)
    score = replace(lm, max_iters=0)
    sig, tau = cfg.exact_lm.render.sigma_px, cfg.exact_lm.render.depth_tau
    todo = []           # (row, frame, backward row) of the frames both passes fitted, not as roll twins
    for i, f in enumerate(merged.frame):
        k = at.get(int(f))
        if (k is not None and forward.valid[i] and backward.valid[k]
                and not _roll_twins(forward.T_camera_shaft[i][:3, :3], backward.T_camera_shaft[k][:3, :3])):
            todo.append((i, int(f), k))

    def prepare(item):
        m = usable_mask(masks(item[1]), cfg)
        return None if m is None else make_views(camera, m, None, cfg.crop_size, cfg.full_size)

    # their masks read and cropped ahead, beside the Gauss-Newton passes (as the passes read them)
    for (i, f, k), views, _ in read_ahead(todo, prepare, cfg.read_ahead):
        if views is None:
            continue
        Tf, qf, Tb, qb = forward.T_camera_shaft[i], forward.q[i], backward.T_camera_shaft[k], backward.q[k]
        Ks, obs, _ = views
        cost_of = lambda T_, q_, have: (have[f][1] if f in have else
                                        view_information(renderer, T_, q_, Ks, obs, sig, tau, cfg.information_offset)[1])
        best = min(cost_of(Tf, qf, information), cost_of(Tb, qb, known))
        Tm = np.eye(4)
        Tm[:3, :3] = rotvec_to_matrix(0.5 * rotvec_from_matrix(Tb[:3, :3] @ Tf[:3, :3].T)) @ Tf[:3, :3]
        Tm[:3, 3] = 0.5 * (Tf[:3, 3] + Tb[:3, 3])
        qm = np.asarray(model.spec.limits.project(0.5 * (qf + qb)[None]), dtype=float)[0]
        Hm, cm = view_information(renderer, Tm, qm, Ks, obs, sig, tau, cfg.information_offset)
        if not cm <= cfg.backward_midpoint * best:
            continue
        r = refine_lm(renderer, model, Ks[k_lm:], obs[k_lm:], torch.as_tensor(Tm), torch.as_tensor(qm), score,
                      terms="iou")
        T[i], q[i], replaced[i], info[f] = Tm, qm, True, (Hm, cm)
        if "loss" in extras:
            extras["loss"][i] = float(r.loss[0])
        if "iou" in extras:
            extras["iou"][i] = float(r.terms["hard_iou"][0])
        if cfg.report_sd:
            for c, v in zip(SD_COLS, information_sd(model, Tm, qm, Hm, cm)):
                if c in extras:
                    extras[c][i] = v
    out = KinematicsTable.from_states(model, merged.frame, merged.time_s, T, q, extras)
    out.T_camera_tooltip[~replaced] = merged.T_camera_tooltip[~replaced]     # the other rows as they were
    out.source = merged.source
    return out, replaced, info


def second_pass(renderer, model, camera: Camera, forward: KinematicsTable, masks, out_csv,
                cfg: TrackConfig | None = None, resume: bool = False, progress=None, fine=None,
                information: dict | None = None) -> tuple[KinematicsTable, dict, dict | None]:
    """``TrackConfig.backward_pass`` after the forward pass: :func:`track_backward` into ``out_csv``, then
    :func:`merge_passes` with ``cfg.backward_tie`` and :func:`midpoint_rows` with ``cfg.backward_midpoint``
    -> (merged table, the backward pass's summary with ``rows_taken`` and ``rows_midpoint``, the merged
    table's information: each row's from the pass it came from or its midpoint's, where ``information``
    (the forward pass's, ``track_frames(information=...)``) is given, else None)."""
    cfg = cfg or TrackConfig()
    known = {} if information is not None else None
    summary = track_backward(renderer, model, camera, forward, masks, out_csv, cfg, resume=resume,
                             progress=progress, fine=fine, information=known)
    backward = read_csv(out_csv)
    table, taken = merge_passes(forward, backward, cfg.backward_tie)
    summary["rows_taken"] = int(taken.sum())
    mode = refine_mode(renderer, fine, model, cfg)
    final = fine if mode is not None else renderer
    mid, mid_info = np.zeros(len(table), bool), {}
    if getattr(final, "has_gauss_newton", False):        # the costs are Gauss-Newton passes
        t0 = time.perf_counter()
        table, mid, mid_info = midpoint_rows(final, model, camera, forward, backward, table, masks, cfg,
                                             information, known, mode)
        summary["seconds_per_stage"]["midpoint"] = time.perf_counter() - t0
    summary["rows_midpoint"] = int(mid.sum())
    if information is None:
        return table, summary, None
    info = {}
    for f, t, m in zip(table.frame, taken, mid):
        src = mid_info if m else known if t else information
        if int(f) in src:
            info[int(f)] = src[int(f)]
    return table, summary, info


class _Raised:
    """An exception of :func:`read_ahead`'s thread, to be raised in the caller."""

    def __init__(self, exc: BaseException):
        self.exc = exc


def read_ahead(items, prepare, depth: int):
    """Yields (item, prepare(item), seconds reading the item) for each item of the iterable ``items``.
    With ``depth`` > 0 a background thread reads and prepares them up to ``depth`` items ahead (video
    decoding and PNG reading release the interpreter lock, so they overlap the caller's work); an
    exception in either is raised here, in the item's place, and closing the generator stops the
    thread.  ``depth`` 0: one after another, in the caller's thread."""
    if depth <= 0:
        yield from _prepared(items, prepare)
        return
    q, stop = queue.Queue(maxsize=depth), threading.Event()

    def put(x):
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work():
        g = _prepared(items, prepare)
        try:
            for x in g:
                if stop.is_set() or not put(x):
                    return
        except BaseException as e:          # raised in the caller, in this item's place
            put(_Raised(e))
            return
        finally:
            g.close()
        put(_END)

    th = threading.Thread(target=work, name="surgipose-read-ahead", daemon=True)
    th.start()
    try:
        while True:
            x = q.get()
            if x is _END:
                return
            if isinstance(x, _Raised):
                raise x.exc
            yield x
    finally:
        stop.set()
        th.join(timeout=5.0)


def _prepared(items, prepare):
    """(item, prepare(item), seconds reading the item) for each item of ``items``, in this thread; the
    source is closed when this generator is."""
    it = iter(items)
    try:
        while True:
            t0 = time.perf_counter()
            try:
                item = next(it)
            except StopIteration:
                return
            dt = time.perf_counter() - t0
            yield item, prepare(item), dt
    finally:
        close = getattr(it, "close", None)
        if close is not None:
            close()


def _one(renderer, model, camera, mask, rgb, prev, vel, cfg: TrackConfig, allow_recheck: bool = True,
         stage: dict | None = None, joint_check: bool = False, fine=None, mode: str | None = None, search=None,
         usual_cost: float | None = None, no_coarse: bool = False, glitch_ok: bool = False,
         suspect_ok: bool = False, alt=None, jump_guard: bool = False, views=None, rise_cost: float | None = None,
         jaws: bool = False, predict_q: bool = False, defer: dict | None = None, rise_cap: float | None = None,
         alt_gain: float = 1.0, confirm: bool = False, noisy: bool = False, alt_hold: dict | None = None,
         alt_moves: bool = False, known: dict | None = None):
    """-> (status, T, q, loss, iou, iterations, coarse_ran, search state); adds seconds per stage to ``stage``.
    ``no_coarse``: never fall back to the coarse estimator (a frame that does not track is "lost"; a
    suspect fit is returned as it is).
    ``mode``: how ``fine`` is used ("hybrid" | "exact", see :class:`TrackConfig`); None: not at all.
    ``search``: in "exact" mode, the search model's own fit of the previous frame (or None).
    ``usual_cost``: what recent tracked frames cost (a re-initialisation far above it is "lost").
    ``glitch_ok``: the frame before tracked well, so a suspect fit is returned as it is and one
    that does not fit at all is "lost", without the coarse search: a single bad mask (a spill, a
    bloat, a part missing) is common, and the search runs if the next frame is no better.
    ``suspect_ok``: the same for a suspect fit that is not far off (after a short mask gap, whose
    frame has no velocity and an older start); one that does not fit runs the search.
    ``alt``: a second start (T, q) (the last good state before a suspect frame); the lower cost wins
    (``alt_gain``: the second start's fit must cost under this x the main one's; ``alt_hold``: a dict: a
    winning second start's fit that jumps from the main one (:func:`_jumps`) is put in ``alt_hold["state"]``
    instead, and the main fit stands; ``alt_moves``: ``alt`` is a state of the previous frame, also fitted
    moved by the same motion prediction as ``prev``, the lower cost of the two taken).
    ``jump_guard``: ``prev`` is the previous frame's state, so a re-initialisation that jumps far from it
    (``TrackConfig.jump_deg`` ...) and fits worse than a suspect frame is "lost".
    ``views``: this frame's crops (:func:`surgipose.crop.make_views` of ``mask``, no colour), made once by
    the caller; None: made here.
    ``rise_cost``: a tracked fit costing more than this also runs the wrist / jaw search (as ``joint_check``);
    ``rise_cap``: ... but not one costing more than this (a noisy video: a bad mask is left to the suspect rule);
    ``jaws``: that search also scans each jaw alone, and on a clean video (not ``noisy``) both jaws turned
    together (:func:`surgipose.coarse.jaw_scan`);
    ``defer``: a dict: that search's winning answer is put in ``defer["state"]`` (for the next frame's second
    start, ``alt``) instead of replacing this frame's fit.
    ``predict_q``: the joints start from their constant-velocity prediction (``cfg.q_velocity``).
    ``confirm``: a tracked fit costing more than ``cfg.max_cost`` runs the coarse search (a costly
    re-initialisation confirmed, ``cfg.confirm_after``); its answer is kept where it fits better.
    ``noisy``: the video's masks are noisy (``cfg.noisy_jump_gain`` applies to the wrist / jaw search).
    ``known``: a dict that gets the information of the frame's fits where their last LM computed it (:func:`_finish`)."""
    stage = stage if stage is not None else {}
    add = lambda k, t: stage.__setitem__(k, stage.get(k, 0.0) + time.perf_counter() - t)
    fine = fine if mode is not None else None
    needs_rgb = cfg.method != "lm" or cfg.lm.uses_rgb      # LM fits silhouettes by default
    views = None if needs_rgb else views

    def finish(T, q, it0):
        return _finish(fine, model, views, T, q, it0, cfg, mode, known=known)

    tracked = None
    search_out = None
    confirming = False
    if prev is not None:
        step, qstep = _motion(vel, cfg.q_velocity if predict_q else 0.0)       # constant-velocity prediction
        try:
            if views is None:
                tc = time.perf_counter()
                views = make_views(camera, mask, rgb if needs_rgb else None, cfg.crop_size, cfg.full_size)
                add("crop", tc)
            Ks, obs, wins = views
            to = time.perf_counter()

            def fit(start, step, start_search, qstep=None):
                """This frame's fit from the state ``start`` moved by ``step`` and its joints by ``qstep``
                (:func:`_motion`; ``start_search``: the search model's own fit there, exact mode, its
                joints moved alike) -> (est or None, this frame's search state)."""
                start = _stepped(start, qstep, model.spec.limits)
                if start_search is not None:
                    start_search = _stepped(start_search, qstep, model.spec.limits)
                T_pred = start[0].copy()
                T_pred[:3, 3] += step
                if mode == "exact":
                    starts, so = _exact_start(renderer, fine, model, Ks, obs, start, T_pred, step, start_search, cfg)
                    e = finish(*starts[0], 0)
                    if len(starts) > 1 and (e is None or e[2] > _suspect(cfg, usual_cost)):
                        e2 = finish(*starts[1], 0)        # the plain prediction, where the search's start ends suspect
                        stage["n_prediction_fits"] = stage.get("n_prediction_fits", 0) + 1
                        if e2 is not None and (e is None or e2[2] < e[2]):
                            stage["n_prediction_kept"] = stage.get("n_prediction_kept", 0) + 1
                            e = e2
                    return e, so
                if cfg.method == "lm":
                    res = refine_lm(renderer, model, Ks, obs, torch.tensor(T_pred), torch.tensor(start[1]), cfg.lm,
                                    terms="iou")
                else:
                    res = refine(renderer, model, Ks, obs, torch.tensor(T_pred, dtype=torch.float32)[None],
                                 torch.tensor(start[1], dtype=torch.float32)[None], cfg.refine)
                if "hard_iou" in res.terms:      # LM reports it from its final render
                    iou = float(res.terms["hard_iou"][0])
                else:
                    iou = hard_iou(renderer, res.T_camera_shaft[0].float(), res.q[0].float(), Ks[-1], obs[-1])
                e = (res.T_camera_shaft[0].double().numpy(), res.q[0].double().numpy(), float(res.loss[0]), iou,
                     int(res.iterations[0])) if res.ok[0] else None
                if e is not None and mode == "hybrid":
                    e = finish(e[0], e[1], e[4])
                return e, None

            try:
                est, search_out = fit(prev, step, search, qstep)
            except (RefineError, ValueError):
                if qstep is None:
                    raise
                est = search_out = None
            if qstep is not None and (est is None or est[2] > _suspect(cfg, usual_cost)):
                # a suspect fit from the joints' prediction (a jaw that stopped or turned back): also
                # from the joints held, and the lower cost wins
                try:
                    est0, so0 = fit(prev, step, search)
                except (RefineError, ValueError):
                    est0 = None
                if est0 is not None and (est is None or est0[2] < est[2]):
                    est, search_out = est0, so0
            if alt is not None and cfg.method == "lm":
                # the frame before was suspect: also start from the last good state before it, which a
                # mask that fooled that fit (a wrong jaw, most often) has not moved
                # (alt_moves: a search's answer at the frame before, also from it moved as the track's start
                # is, by its constant-velocity step; the lower cost of the two. The moved start alone: the
                # 1200-frame noisy dvrk_model video, seed 3, 66.5 -> 69.8 % within, but the 60-frame noisy
                # tissue lift, seed 5, 36.7 -> 26.7 %; both starts: 36.7 % there)
                est2 = so2 = None
                for a_step, a_qstep in [(np.zeros(3), None)] + ([(step, qstep)] if alt_moves else []):
                    try:
                        e2 = fit(alt, a_step, None, a_qstep)
                    except (RefineError, ValueError):     # (with no second start's fit the main fit stands)
                        continue
                    if e2[0] is not None and (est2 is None or e2[0][2] < est2[2]):
                        est2, so2 = e2
                if est2 is not None and (est is None or est2[2] < alt_gain * est[2]):
                    if alt_hold is not None and est is not None and _jumps(model, est[:2], est2[:2], cfg):
                        alt_hold["state"] = (est2[0], est2[1])
                        stage["n_answer_held"] = stage.get("n_answer_held", 0) + 1
                    else:
                        est, search_out = est2, so2
                        stage["n_alt_kept"] = stage.get("n_alt_kept", 0) + 1
            add("optimise", to)
            if est is not None and est[3] >= cfg.min_iou:
                tracked = ("tracked", *est)
                suspect = _suspect(cfg, usual_cost)
                rise = (rise_cost is not None and tracked[3] > rise_cost
                        and not (rise_cap is not None and tracked[3] > rise_cap))
                if (joint_check or rise) and cfg.method == "lm":
                    tj = time.perf_counter()
                    exact = mode == "exact"
                    # on a clean video the search's answers are refined deeper and the jaws' yaw is scanned too;
                    # on a noisy one, as a frame is, and the best noisy_jaw_lines jaw lines alone (a jaw's cost
                    # is a weak cue there)
                    deep = exact and cfg.joint_iters > 0 and not noisy
                    jcfg = (replace(cfg, exact_lm=replace(cfg.exact_lm, max_iters=cfg.joint_iters, tol=cfg.deep_tol))
                            if deep else cfg)
                    b = joint_recheck(renderer, model, camera, mask, wins[-1], Ks, obs, tracked[1], tracked[2],
                                      cfg.coarse)
                    if b is not None and fine is not None:
                        b = _finish(fine, model, views, b[0], b[1], 0, jcfg, mode)
                    if jaws:
                        qs = jaw_scan(fine if exact else renderer, model, camera, mask, wins[-1], tracked[1],
                                      tracked[2], cfg.coarse, yaw=not noisy)
                        # each line's best refined as the answers are ("exact": the mesh LM alone); the lowest cost
                        for qj in ([] if qs is None else qs[:cfg.noisy_jaw_lines] if noisy else qs):
                            b2 = (_finish(fine, model, views, tracked[1], qj, 0, jcfg, mode) if exact
                                  else fit((tracked[1], qj), np.zeros(3), None)[0])
                            if b2 is not None and (b is None or b2[2] < b[2]):
                                b = b2
                    ref = tracked[3]          # what an answer must beat: the track refined as long as the answers
                    if deep and b is not None:
                        d = _finish(fine, model, views, tracked[1], tracked[2], 0, jcfg, mode)
                        ref = min(ref, d[2]) if d is not None else ref
                    add("joint_check", tj)
                    stage["n_joint_checks"] = stage.get("n_joint_checks", 0) + 1
                    if (b is not None and b[2] < cfg.joint_gain * ref and b[3] >= cfg.min_iou
                            and not (noisy and not rise and _weak_jump(model, tracked, b, cfg, suspect))):
                        stage["n_joint_kept"] = stage.get("n_joint_kept", 0) + 1
                        if defer is not None and not joint_check:
                            defer["state"] = (b[0], b[1])    # the next frame tells (one noisy frame cannot)
                        else:
                            tracked = ("tracked", b[0], b[1], b[2], b[3], tracked[5])
                            search_out = None            # the search state no longer matches
                # a suspect fit is re-checked with the coarse estimator at most every recheck_every
                # frames; a far worse one (lost_factor x that threshold) always is
                # (suspect: above suspect_factor x what this video's frames cost, or max_cost before
                # there are any: noisy masks cost more, and a re-initialisation there is a coin toss)
                far = tracked[3] > cfg.lost_factor * suspect
                stays = (cfg.method != "lm" or tracked[3] <= suspect or glitch_ok
                         or ((suspect_ok or not allow_recheck) and not far))
                # a fit that stays runs the search all the same where it confirms a costly re-initialisation
                confirming = stays and confirm and cfg.method == "lm" and tracked[3] > cfg.max_cost
                if stays and not confirming:
                    return (*tracked, False, search_out)
                if confirming:
                    stage["n_confirm"] = stage.get("n_confirm", 0) + 1
                elif cfg.deep_iters > 0 and cfg.method == "lm" and mode == "exact":
                    # the per-frame LM's few iterations may have stopped short of the track's own minimum
                    # (the mesh on both crops, deep_iters iterations; a refinement error falls through to the search)
                    stage["n_deep_fits"] = stage.get("n_deep_fits", 0) + 1
                    td = time.perf_counter()
                    d = _finish(fine, model, views, tracked[1], tracked[2], 0, replace(
                        cfg, exact_lm=replace(cfg.exact_lm, max_iters=cfg.deep_iters, tol=cfg.deep_tol)), mode)
                    add("optimise", td)
                    if d is not None and d[2] <= suspect and d[2] < tracked[3] and d[3] >= cfg.min_iou:
                        stage["n_deep_kept"] = stage.get("n_deep_kept", 0) + 1
                        return ("tracked", *d, False, None)     # (the search state no longer matches)
        except (RefineError, ValueError):
            pass
        if tracked is None and glitch_ok and cfg.method == "lm":
            return "lost", None, None, np.nan, np.nan, 0, False, None
    if no_coarse:
        return ("lost", None, None, np.nan, np.nan, 0, False, None) if tracked is None else (*tracked, False, search_out)
    tk = time.perf_counter()
    try:
        c = coarse_estimate(renderer, model, camera, mask, rgb, cfg.coarse, fine=fine)
        T, q, loss, iou = c.T_camera_shaft, c.q, c.loss, c.iou
        if fine is not None:         # the same final step as a tracked frame: comparable costs
            if views is None:
                views = make_views(camera, mask, None, cfg.crop_size, cfg.full_size)
            b = finish(T, q, 0)
            if b is not None:
                T, q, loss, iou = b[:4]
            if prev is not None:     # continuity breaks the near tie of the 180-degree roll twin
                # (refined as far as the coarse answer was, so that its cost is comparable)
                n = cfg.twin_polish_iters
                deep = replace(cfg, exact_lm=replace(cfg.exact_lm, max_iters=max(cfg.exact_lm.max_iters, n)),
                               fine_lm=replace(cfg.fine_lm, max_iters=max(cfg.fine_lm.max_iters, n)))
                tw = _finish(fine, model, views, *roll_twin(T, q), 0, deep, mode)
                if (tw is not None and tw[2] <= cfg.twin_tie * loss and tw[3] >= cfg.min_iou
                        and rotation_angle(tw[0][:3, :3], prev[0][:3, :3]) < rotation_angle(T[:3, :3], prev[0][:3, :3])):
                    T, q, loss, iou = tw[:4]
    except (RefineError, ValueError):
        if confirming:                   # the track stands, as it was
            return (*tracked, False, search_out)
        return (*tracked, True, None) if tracked is not None else ("lost", None, None, np.nan, np.nan, 0, True, None)
    finally:
        add("coarse", tk)
    if tracked is not None and not loss < 0.8 * tracked[3]:
        # the suspect track still explains the frame best (a confirmation that the track passes is no
        # re-check: the re-check and wrist / jaw schedules go on as they were)
        return (*tracked, not confirming, search_out)
    # iou: hard IoU in the distal crop; a fit far worse than a track's is no re-initialisation
    ok = iou >= cfg.min_iou and not loss > cfg.lost_factor * cfg.max_cost
    if usual_cost is not None and loss > cfg.lost_factor * usual_cost:
        ok = False                       # far worse than this video's fits: not the tool (or not its mask)
    if ok and jump_guard and loss > _suspect(cfg, usual_cost) and _jumps(model, prev, (T, q), cfg):
        ok = False
    if confirming:
        if not ok:                       # the track stands: a confirmation never loses a tracked frame
            return (*tracked, False, search_out)
        stage["n_confirm_kept"] = stage.get("n_confirm_kept", 0) + 1
    status = "reinitialised" if ok else "lost"
    search_new = None
    if ok and mode == "exact":           # the search model's own fit here, so that the next frame has its motion
        search_new = _converged(renderer, model, _search_views(views, cfg), (T, q), cfg.lm)[1]
    return status, T, q, loss, iou, cfg.coarse.lm_iters, True, search_new


def _resumed_track(old, own, cfg: TrackConfig) -> dict | None:
    """What a resumed run takes over from the rows ``old`` (a :class:`KinematicsTable` read back, in the
    order they were tracked; ``own``: a frame's number -> its position in that order): "prev" (T, q) and
    "prev_ok" (position) of the last row with an estimate, "recent": the costs of the last 15 tracked rows,
    "vel": the motion of the last two rows where they are consecutive tracked ones, "last_init": the last
    re-initialisation's position, "blind_at": the last tracked row whose jaw_sd is over ``cfg.blind_deg``
    with no row under ``cfg.seen_deg`` after it, within ``cfg.regain_window``, and "regain": the searches
    due where the last row is that row (TrackConfig.regain_checks) -> None where no row has an estimate."""
    status = old.extras.get("status")
    has = np.flatnonzero(old.valid).tolist()
    if not has:
        return None
    pos = [own(int(f)) for f in old.frame]
    tracked = [i for i in has if status is None or status[i] == "tracked"]
    loss = old.extras.get("loss")
    recent = ([] if loss is None else [float(loss[i]) for i in tracked if np.isfinite(float(loss[i]))])[-15:]
    last, vel = has[-1], None
    if (len(has) > 1 and (status is None or status[last] == "tracked") and pos[last] - pos[has[-2]] == 1):
        b = has[-2]
        vel = (old.T_camera_shaft[last], old.T_camera_shaft[b], old.q[last], old.q[b])
    inits = [i for i in has if status is not None and status[i] == "reinitialised"]
    blind_at, armed_at = None, None
    sd = old.extras.get("jaw_sd")
    if sd is not None:          # the tracker's own rule over the rows (a NaN sd, not reported, changes nothing)
        for i in tracked:
            blind_at, armed = _regain_rule(blind_at, pos[i], math.degrees(float(sd[i])), cfg)
            armed_at = i if armed else armed_at
        if blind_at is not None and pos[last] - blind_at > cfg.regain_window:
            blind_at = None
    # the searches an arming row starts run on the rows after it: due only where it is the last row
    regain = cfg.regain_checks if armed_at == last else 0
    return {"prev": (old.T_camera_shaft[last], old.q[last]), "prev_ok": pos[last], "recent": recent, "vel": vel,
            "last_init": pos[inits[-1]] if inits else None, "blind_at": blind_at, "regain": regain}


def _regain_rule(blind_at, idx: int, jaw_sd_deg: float, cfg: TrackConfig):
    """One tracked row of the regain rule (TrackConfig.regain_checks): the row at ``idx`` with ``jaw_sd_deg``
    after the last blind row ``blind_at`` (or None) -> (the last blind row now, whether the row arms the
    searches: its jaw shows again within the window)."""
    if jaw_sd_deg > cfg.blind_deg:
        return idx, False
    if jaw_sd_deg < cfg.seen_deg and blind_at is not None and idx - blind_at <= cfg.regain_window:
        return None, True
    return blind_at, False


def _motion(vel, q_velocity: float):
    """The constant-velocity prediction from ``vel`` (T now, T before, q now, q before; or None) ->
    (step (3,): the shaft origin's last step, qstep (3,) or None: ``q_velocity`` x the joints' last
    step; 0: None).  The rotation is not predicted: its start is the last frame's (a predicted turn,
    0.8 x the last, lost 0.02 of the noisy-mask frames within 5 mm / 5 deg on the 60-frame videos)."""
    if vel is None:
        return np.zeros(3), None
    qstep = q_velocity * (np.asarray(vel[2]) - np.asarray(vel[3])) if q_velocity > 0 else None
    return vel[0][:3, 3] - vel[1][:3, 3], qstep


def _scaled_vel(vel, k: float):
    """``vel`` (T now, T before, q now, q before) with the translation and joint steps scaled by ``k`` (the
    rotation is not predicted, :func:`_motion`): the prediction over ``k`` frames, or a step over ``1/k``."""
    Tn, Tb, qn, qb = vel
    Tk = np.array(Tb, dtype=float)
    Tk[:3, 3] = Tn[:3, 3] - k * (Tn[:3, 3] - Tb[:3, 3])
    return Tn, Tk, qn, np.asarray(qn) - k * (np.asarray(qn) - np.asarray(qb))


def _stepped(state, qstep, limits):
    """The state (T, q) with its joints moved by ``qstep`` onto the coupled limits (None: as it is)."""
    return state if qstep is None else (state[0], limits.project(np.asarray(state[1]) + qstep))


def _backfill(renderer, model, camera, back, pending, last, vel, cfg: TrackConfig, stage, fine, mode, cfg_f):
    """Fit the frames ``back`` [(row index in ``pending``, frame, mask), ...] (a re-initialisation and
    the frames tracked after it; the last is this frame, whose state is ``last``) again in reverse, each
    from the state fitted after it, and replace the pose of each held row where that fit costs at most
    ``cfg.backfill_tie`` x the row's own.  Stops where the backward track does not track."""
    state, nxt = last, back[-1][1]
    bvel = (vel[1], vel[0], vel[3], vel[2]) if vel is not None else None     # the forward step, reversed
    for k, idx, m in reversed(back[:-1]):
        res = _one(renderer, model, camera, m, None, state, bvel if idx == nxt - 1 else None, cfg_f, False, stage,
                   False, fine, mode, None, None, no_coarse=True)
        if res[0] != "tracked":
            break
        if res[3] <= cfg.backfill_tie * float(pending[k]["loss"]):
            _replace_row(model, pending[k], *res[1:5])
            stage["n_backfilled"] = stage.get("n_backfilled", 0) + 1
        bvel = (res[1], state[0], res[2], state[1]) if idx == nxt - 1 else None
        state, nxt = (res[1], res[2]), idx


def _replace_row(model, row: dict, T, q, loss, iou):
    """A held row takes another estimate of its frame (its status and timing stay)."""
    row.update(KinematicsTable.from_states(model, [row["frame"]], [row["time_s"]], T[None], q[None]).row(0))
    row.update(loss=loss, iou=iou, _state=(T, q))


def _jumps(model, a, b, cfg: TrackConfig) -> bool:
    """Whether state ``b`` (T_camera_shaft, q) is farther from ``a`` than a tool moves between two frames
    (``cfg.jump_deg`` of shaft rotation, ``cfg.jump_joint_deg`` of a dVRK joint, ``cfg.jump_mm`` of tip)."""
    if cfg.jump_deg <= 0:
        return False
    (Ta, qa), (Tb, qb) = a, b
    tip = model.tooltip_numpy(np.stack([qa, qb]))[:, :3, 3]
    move = np.linalg.norm((Ta[:3, :3] @ tip[0] + Ta[:3, 3]) - (Tb[:3, :3] @ tip[1] + Tb[:3, 3]))
    dj = np.abs(np.asarray(q_model_to_dvrk(qb)) - np.asarray(q_model_to_dvrk(qa)))
    return bool(np.degrees(rotation_angle(Ta[:3, :3], Tb[:3, :3])) > cfg.jump_deg or move > 1e-3 * cfg.jump_mm
                or np.degrees(dj).max() > cfg.jump_joint_deg)


def _weak_jump(model, tracked, answer, cfg: TrackConfig, suspect: float) -> bool:
    """Whether a search's ``answer`` (T, q, cost, ...) jumps from the ``tracked`` fit ("tracked", T, q, cost, ...)
    on too little evidence (``cfg.noisy_jump_gain``): it costs at least that x the track's, or the track's
    fit costs more than ``suspect`` (:func:`_suspect`: its mask is more likely bad than the track wrong)."""
    if not cfg.noisy_jump_gain > 0 or not _jumps(model, tracked[1:3], answer[:2], cfg):
        return False
    return answer[2] >= cfg.noisy_jump_gain * tracked[3] or tracked[3] > suspect


def _held(cfg: TrackConfig, cost: float) -> TrackConfig:
    """``cfg`` with its per-frame LMs' priors set for a frame whose recent fits cost ``cost``: the
    rotation's ``cfg.rot_prior`` x cost per rad^2, the joints' at least ``cfg.q_prior`` x cost
    (unchanged when both are 0)."""
    w, wq = cfg.rot_prior * cost, cfg.q_prior * cost
    if not (w > 0 or wq > 0):
        return cfg
    return replace(cfg, **{k: replace(getattr(cfg, k), w_prior_rot=w, w_prior_q=max(getattr(cfg, k).w_prior_q, wq))
                           for k in ("lm", "fine_lm", "exact_lm")})


def _suspect(cfg: TrackConfig, usual_cost: float | None) -> float:
    """The cost above which a tracked fit is suspect: ``suspect_factor`` x what this video's frames
    usually cost (``usual_cost``, at least ``recent_floor``), or ``max_cost`` before any is known."""
    return cfg.suspect_factor * usual_cost if usual_cost else cfg.max_cost


def _finish(fine, model, views, T, q, it0, cfg: TrackConfig, mode, known: dict | None = None):
    """The last LM of a frame, through the fine renderer ("hybrid": ``cfg.fine_lm`` on the distal
    crop; "exact": ``cfg.exact_lm`` on both) -> (T, q, cost, iou, its) or None.  ``known``: a dict (a row's, in
    :func:`track_frames`) that gets the fit's information (H, cost) at its result under :func:`_state_key`,
    where it is the rows' own (:func:`_same_information`)."""
    k, lm = (-1, cfg.fine_lm) if mode == "hybrid" else (0, cfg.exact_lm)
    want = known is not None and _same_information(cfg, mode) and all(o.parts is None for o in views[1])
    r = refine_lm(fine, model, views[0][k:], views[1][k:], torch.as_tensor(T), torch.as_tensor(q), lm, terms="iou",
                  normal=want)
    if not r.ok[0]:
        return None
    out = (r.T_camera_shaft[0].double().numpy(), r.q[0].double().numpy(), float(r.loss[0]),
           float(r.terms["hard_iou"][0]), it0 + int(r.iterations[0]))
    if want and r.normal is not None:
        known[_state_key(out[0], out[1])] = r.normal
    return out


def _same_information(cfg: TrackConfig, mode) -> bool:
    """Whether the "exact" mode's last LM (``cfg.exact_lm``, both crops, the mesh) computes the very information
    that the rows' standard deviations and the smoother use (:func:`surgipose.smooth.view_information` with
    ``cfg.information_offset``): the silhouette alone (on crops without parts), weighted 1, the same mask-offset
    nuisance (refine_lm gives the information only on its analytic path without a contour term)."""
    lm = cfg.exact_lm
    return mode == "exact" and lm.w_sil == 1.0 and lm.w_rgb == 0 and lm.offset_prior == cfg.information_offset


def _state_key(T, q) -> bytes:
    """A state's key in a row's known information: its numbers' bytes (the very state, not one near it)."""
    return np.asarray(T, np.float64).tobytes() + np.asarray(q, np.float64).tobytes()


def _twin_tracks_well(cost: float, main: float, usual: float | None, n: int, cfg: TrackConfig) -> bool:
    """Whether the roll twin tracked beside the track over its window of ``n`` frames (summed cost ``cost``;
    the track's ``main``) tracks well enough to be compared with it: at most ``cfg.twin_usual_factor`` x
    what the video's frames usually cost (``usual`` per frame; None: not known yet, any cost), or x the
    track's own where that is more (a noisy stretch costs both more)."""
    return usual is None or cost <= cfg.twin_usual_factor * max(usual * n, main)


def _twin_checks(pending, rows, mask, views, main, twin, cfg: TrackConfig, rgb=None) -> list:
    """The frames of a twin's window on which :func:`_twin_replaces` compares the two, as (mask, views,
    main state, twin state, colour): this frame (``mask``, ``views``, the track's ``main``, the
    ``twin`` and the frame's ``rgb``) and, of the held-back rows ``rows`` ((row index in ``pending``,
    the twin's fit)), the first and evenly between, up to ``cfg.twin_check_frames`` in all (only rows
    whose crops were kept)."""
    n = len(rows)
    picks = np.unique(np.round(np.linspace(n - 1, 0, max(cfg.twin_check_frames, 1))).astype(int)) if n else []
    out = []
    for p in picks:
        k, tw = rows[p]
        r = pending[k]
        if p == n - 1 or r.get("_state") is None or r.get("_views") is None or tw[1] is None:
            continue
        out.append((r.get("_mask"), r["_views"], r["_state"], (tw[1], tw[2]), r.get("_rgb")))
    return out + [(mask, views, main, twin, rgb)]


def _twin_replaces(renderer, fine, model, camera, checks, cfg: TrackConfig, stage, tracked_better: bool,
                   can_wait: bool = False, memo: dict | None = None) -> bool | None:
    """Whether the roll twin replaces the track at the end of its window.  Both are refined to
    convergence (``cfg.twin_polish_iters`` LM iterations) on the frames ``checks`` ((mask, views or
    None, main state, twin state, colour or None) each, see :func:`_twin_checks`).

    Where every check frame has its colour (``cfg.twin_rgb``), the evidence of both cues is summed
    over the frames: log(twin / track) of the converged silhouette costs and of the colour errors
    (:func:`twin_colour_error`: the shading of the wrist's one-sided parts), each frame's clipped to
    +-``cfg.twin_evidence_clip`` (one frame whose fit went astray, colour error 1.8x, does not outvote
    four), and the twin replaces the track where that sum is negative; the frames are refined in turn
    until those left (each adding at most 2 clips) cannot change its sign.  A noisy mask's silhouette
    alone picks the truth over its twin on 66 % of frames (dvrk_model, seeds 2-4, states converged
    from the truth), the colour on 83 %;
    over 5 frames the sum picks it in 98 % of windows (silhouette sums alone: 69 % over 3); the
    tracker checks every frame of its window (``cfg.twin_check_frames``).  The
    silhouette's log ratios are larger where the mask is exact, and then weigh the more.

    Each side is a roll family rather than one state (``cfg.twin_cross``): its converged state or the
    roll twin of the other side's converged state refined, whichever fits the better.  A start that
    lags the motion can settle in a local minimum of its own roll (dvrk_model needle pickup seed 2,
    noisy masks: the track's yaw 10 deg off on frames 7-9, costing 1.12e-3 where the twin of the
    converged twin reached 7.6e-4 at the truth's roll); compared state to state, the window summed
    -0.22 and the twin replaced the right track, family to family +0.34.

    Without colour the twin replaces the track when its tracked costs were the lower
    (``tracked_better``) and, converged, it still fits them better in sum: the tracked costs come from
    a few LM iterations per frame, so they also measure how far each track lags the motion (with exact
    masks a lagging track in the right basin summed 30 % more than its twin, dvrk replay), and on one
    frame alone the renderer's model error can favour the twin.

    ``can_wait`` (the window may still grow: ``cfg.twin_max_frames``): a colour comparison whose evidence
    lies within +-``cfg.twin_margin`` returns None, and the tracker follows both for ``cfg.twin_frames``
    more frames before comparing again over the longer window.  A fresh start on a closed, straight
    wrist casts nearly the same silhouette and shading as its twin; the frames after it, as the jaws
    open, tell them apart (dvrk_model needle pickup seed 5, noisy masks: -0.05 over the first 10 frames,
    where the twin was taken and the whole video came out its twin, within 0.00; -0.06 over 20, +0.64
    over 30: the track kept, 0.85)."""
    checks = [c for c in checks if c[2] is not None and (c[0] is not None or c[1] is not None)]
    colour = (cfg.twin_rgb and bool(checks) and all(c[0] is not None and c[4] is not None for c in checks))
    if cfg.twin_polish_iters <= 0 or not checks:
        return tracked_better
    if not (tracked_better or colour):
        return False
    margin = cfg.twin_margin if can_wait else 0.0
    evidence, sil = _twin_evidence(renderer, fine, model, camera, checks, cfg, stage, colour, margin, memo)
    if evidence is not None:
        return None if abs(evidence) < margin else evidence < 0.0
    return tracked_better and sil[:, 0].sum() > sil[:, 1].sum()


def _twin_evidence(renderer, fine, model, camera, checks, cfg: TrackConfig, stage, colour: bool, margin: float = 0.0,
                   memo: dict | None = None):
    """The comparison of :func:`_twin_replaces` -> (the summed clipped log ratios (twin / track) of the
    silhouette costs and colour errors, or None without colour; per check frame the converged
    (track, twin) silhouette costs, array).  The frames are compared in turn until those left cannot
    move the sum across 0 or across +-``margin``.  ``memo``: a dict kept over a window's comparisons; a
    held row compared again (a window that waited) reuses its converged states and colour errors."""
    t0 = time.perf_counter()
    lm = replace(cfg.exact_lm, max_iters=cfg.twin_polish_iters, tol=1e-4, w_prior_rot=0.0)
    ren = fine if fine is not None else renderer
    cr = twin_colour_renderer(ren, model) if colour else None
    k = cfg.twin_evidence_clip
    sil, evidence = [], 0.0        # per check frame: converged (track, twin) costs; the clipped log ratios' sum
    for n, (mask, views, main, twin, rgb) in enumerate(checks):
        # (a row's crops and both states are the same objects and values in each comparison of a window)
        key = (None if memo is None or views is None else
               (id(views),) + tuple(np.asarray(a).tobytes() for a in (*main, *twin)))
        done = memo.get(key) if key is not None else None
        if done is None:
            views = make_views(camera, mask, None, cfg.crop_size, cfg.full_size) if views is None else views
            done = {"sil": _converged_family(ren, model, views, main, twin, lm, cfg)}
            if key is not None:
                memo[key] = done
        c, st = done["sil"]
        sil.append(c)
        if colour:
            if "colour" not in done:
                done["colour"] = ([twin_colour_error(cr, model, camera, mask, image_of(rgb), *st[j], cfg.twin_rgb_size)
                                   for j in range(2)] if None not in st else [np.inf, np.inf])
            e = done["colour"]
            if not (np.isfinite(c + e).all() and (np.array(c + e) > 0).all()):
                colour = False             # a fit or a colour error failed: the silhouette rule decides
                continue
            evidence += float(np.clip(np.log(c[1] / c[0]), -k, k) + np.clip(np.log(e[1] / e[0]), -k, k))
            left = 2 * k * (len(checks) - n - 1)     # the most the frames left can move it (each +-2 clips)
            if abs(evidence) > left + margin or abs(evidence) + left < margin:
                break
    if colour:
        stage["n_twin_colour"] = stage.get("n_twin_colour", 0) + 1
    stage["optimise"] += time.perf_counter() - t0
    return (evidence if colour else None), np.array(sil)


def _converged_family(ren, model, views, main, twin, lm, cfg: TrackConfig):
    """The track's state ``main`` and the ``twin`` refined to convergence on one frame's crops -> ([cost,
    cost], [state, state]) (inf, None where a fit fails); with ``cfg.twin_cross`` each side is its roll
    family's best: its own converged state or the roll twin of the other's converged state, refined."""
    c, st = [np.inf, np.inf], [None, None]
    for j, S in enumerate((main, twin)):
        c[j], st[j] = _converged(ren, model, views, S, lm)
    if cfg.twin_cross and None not in st:
        # where one start settled in a local minimum of its own (a yaw 10 deg off) the roll twin of the
        # other's converged state can lie in the better basin of its roll
        for j, (cx, sx) in enumerate([_converged(ren, model, views, roll_twin(*st[1 - j]), lm) for j in range(2)]):
            if cx < c[j]:
                c[j], st[j] = cx, sx
    return c, st


def _converged(renderer, model, views, S, lm):
    """(cost, state) of ``S`` refined by the LM ``lm`` on the crops ``views``; (inf, None) where it fails
    (a refinement error, or a result that is not usable)."""
    try:
        r = refine_lm(renderer, model, views[0], views[1], torch.as_tensor(S[0]), torch.as_tensor(S[1]), lm)
    except (RefineError, ValueError):
        return np.inf, None
    if not r.ok[0]:
        return np.inf, None
    return float(r.loss[0]), (r.T_camera_shaft[0].double().numpy(), r.q[0].double().numpy())


def twin_colour_renderer(renderer, model):
    """The renderer :func:`twin_colour_error` draws with: a mesh renderer at 2 x 2 samples per pixel
    (half the time of 4 x 4, the same ratios), sharing ``renderer``'s meshes; any other as it is."""
    if getattr(renderer, "backend", None) == "mesh" and renderer.S > 2:
        from .render.mesh import MeshRenderer

        return MeshRenderer(model, meshes=renderer.meshes, supersample=2)
    return renderer


def twin_colour_error(renderer, model, camera, mask, image, T, q, size: int = 256) -> float:
    """How badly the colour render of the state (``T``, ``q``) explains the frame's colour ``image``
    in the distal crop (``size`` px: the wrist and jaws, where a state and its roll twin differ): the
    mean squared residual over the pixels (inside the image) both the mask and the render cover, after a
    gain and offset per part (shaft, wrist, each jaw, where the render puts it) and channel fitted by
    least squares -> float (inf with under 16 such pixels).  The shading within each part and where the
    render puts the parts' boundaries count, not the parts' colours: the renderer's albedos and headlight
    are not the video's (a real LND's shaft is black, its wrist metal).  One gain and offset for all the
    parts took the renderer's shaft-to-wrist contrast for evidence: dvrk_model noisy videos rendered with
    a black shaft, a light 5 mm off the lens and shinier metal came out wholly the roll twin in 5 of 16
    (seeds 1-4), against none as rendered by default; fitted per part, none of either (seeds 1-8:
    1 of 32 with that rendering, none by default)."""
    from .render.base import RenderSettings

    o, K, _ = make_observation(camera, mask, image, distal_window(mask), size)
    out = renderer.render(torch.as_tensor(T, dtype=torch.float64)[None], torch.as_tensor(q, dtype=torch.float64)[None],
                          K.double(), (size, size), RenderSettings(want_rgb=True, want_parts=True, want_depth=False))
    sel = (o.mask.numpy() > 0.5) & (out.alpha[0].numpy() > 0.5) & (np.asarray(o.valid) > 0.5)   # (valid: inside the image)
    rgb, obs, pa = out.rgb[0].numpy(), o.rgb.numpy(), out.part_alpha[0].numpy()
    err, n = 0.0, 0
    for part_alpha in pa:                # (each part of surgipose.tool.PARTS)
        ps = sel & (part_alpha > 0.5)
        if ps.sum() < 4:                 # (a gain and offset need a few pixels)
            continue
        a, b = rgb[ps].reshape(-1, 3), obs[ps].reshape(-1, 3)
        A = np.stack([np.zeros(len(a)), np.ones(len(a))], 1)
        for c in range(3):
            A[:, 0] = a[:, c]
            coef = np.linalg.lstsq(A, b[:, c], rcond=None)[0]
            err += float(np.sum((A @ coef - b[:, c]) ** 2))
        n += len(a)
    return err / n if n >= 16 else np.inf


def _start_twin(renderer, model, camera, mask, T, q, cfg: TrackConfig, fine, mode, views=None):
    """The roll twin of a re-initialised state, refined on the same frame like the state itself
    (the search model's LM, then the same final step) -> the twin record the tracker follows, or None.
    ``views``: the frame's silhouette crops when the caller has them."""
    T2, q2 = roll_twin(T, q)
    views = make_views(camera, mask, None, cfg.crop_size, cfg.full_size) if views is None else views
    sK, sobs = _search_views(views, cfg) if mode == "exact" and fine is not None else views[:2]   # the twin's search state
    r = refine_lm(renderer, model, sK, sobs, torch.tensor(T2), torch.tensor(q2), cfg.lm, terms="iou")
    if not r.ok[0]:
        return None
    S = (r.T_camera_shaft[0].double().numpy(), r.q[0].double().numpy())
    if fine is not None and mode is not None:
        first = _finish(fine, model, views, *S, 0, cfg, mode)
        if first is None:
            return None
    else:
        first = (*S, float(r.loss[0]), float(r.terms["hard_iou"][0]))
    return {"prev": first[:2], "vel": None, "search": S if mode == "exact" else None, "gap": False, "cost": 0.0,
            "main": 0.0, "rows": [], "first": first[:4]}


def _check_exact(cfg: TrackConfig):
    """ValueError where the "exact" mode's options (``exact_search_crops``, ``exact_prediction``) are unknown."""
    if cfg.exact_search_crops not in ("full", "both"):
        raise ValueError(f"unknown exact_search_crops '{cfg.exact_search_crops}' (full | both)")
    if cfg.exact_prediction not in ("always", "suspect"):
        raise ValueError(f"unknown exact_prediction '{cfg.exact_prediction}' (always | suspect)")


def _search_views(views, cfg: TrackConfig):
    """The crops the "exact" mode's search LM fits (``cfg.exact_search_crops``) of a frame's (Ks, obs, ...)
    -> (Ks, obs): the whole-mask crop (:func:`surgipose.crop.make_views` puts it first) or both."""
    n = 1 if cfg.exact_search_crops == "full" else len(views[0])
    return views[0][:n], views[1][:n]


def _exact_start(renderer, fine, model, Ks, obs, prev, T_pred, step, search, cfg: TrackConfig):
    """Starts of the "exact" mode's LM -> ([(T, q), ...]: the first is fitted, a second only where that
    fit ends suspect; search state of this frame or None).

    The search renderer's LM runs from its own previous fit (``search``; on the crops
    ``cfg.exact_search_crops``), so its frame-to-frame change is motion, not the offset of its model
    error; applied in the tool frame to the previous exact state it is one candidate start, the
    constant-velocity prediction the other (``cfg.exact_prediction``: "always": the fine renderer's
    cost on the distal crop orders the two; "suspect": the search's start first).  Without a previous
    search fit only the prediction is used (and the search fit of this frame is made from it)."""
    _check_exact(cfg)
    if search is not None:
        S0, qs0 = search[0].copy(), search[1]
        S0[:3, 3] += step
    else:
        S0, qs0 = T_pred, prev[1]
    sK, sobs = _search_views((Ks, obs), cfg)
    r = refine_lm(renderer, model, sK, sobs, torch.tensor(S0), torch.tensor(qs0), cfg.lm, terms=False)
    if not r.ok[0]:
        return [(T_pred, prev[1])], None
    S1, qs1 = r.T_camera_shaft[0].double().numpy(), r.q[0].double().numpy()
    if search is None:
        return [(T_pred, prev[1])], (S1, qs1)
    cands = [(prev[0] @ np.linalg.inv(search[0]) @ S1, prev[1] + (qs1 - search[1])), (T_pred, prev[1])]
    if cfg.exact_prediction == "always":
        cost0 = replace(cfg.exact_lm, max_iters=0)
        order = cands[::-1]         # a tie goes to the prediction
        costs = [float(refine_lm(fine, model, Ks[-1:], obs[-1:], torch.tensor(T), torch.tensor(q), cost0,
                                 terms=False).history[0, 0]) for T, q in order]   # judged on the distal crop (the wrist and jaws: where they differ)
        return [order[int(np.argmin(costs))]], (S1, qs1)
    return cands, (S1, qs1)


def usable_mask(m, cfg: TrackConfig):
    """A frame's mask as the tracker fits it: small enclosed holes filled (``cfg.fill_holes``); None
    where there is none or it has fewer than ``cfg.min_mask_px`` pixels (the frame is "no_mask")."""
    if m is not None and cfg.fill_holes > 0:
        m = fill_small_holes(m, cfg.fill_holes)
    return None if m is None or m.sum() < cfg.min_mask_px else m


def tracked_information(renderer, table, camera: Camera, masks, cfg: TrackConfig | None = None, progress=None,
                        known: dict | None = None):
    """Each row's Gauss-Newton information for the ``"information"`` smoother
    (:func:`surgipose.smooth.frame_information`), with the masks prepared as the tracker prepared them
    (small holes filled; a mask under ``cfg.min_mask_px`` is none) and its crops and edge sharpness.
    ``renderer``: the tracker's final one (``fine`` where it had one).  ``known``: frame index ->
    (H, cost) already made (``track_frames(information=...)``); only the other rows read their masks.
    -> (H (N, 9, 9), cost (N,))."""
    from .smooth import frame_information

    cfg = cfg or TrackConfig()
    known = known or {}
    H, cost = frame_information(renderer, table, camera,
                                lambda i: None if i in known else usable_mask(masks(i), cfg), cfg.crop_size,
                                cfg.full_size, cfg.exact_lm.render.sigma_px, cfg.exact_lm.render.depth_tau,
                                progress=progress, offset_prior=cfg.information_offset)
    for k, f in enumerate(table.frame):
        if int(f) in known:
            H[k], cost[k] = known[int(f)]
    return H, cost

