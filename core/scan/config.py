"""The scan's settings: one commented dataclass, every setting and its default once (no bpy).

Front ends only translate: the CLI builds its flags from these fields (their ``help`` metadata
included), the Blender property group converts to a :class:`ScanConfig` in one function, and
:meth:`ScanConfig.validate` names settings by their field names, which each front end renders
in its own words (``--eval-views``, "Held-out Views") through :meth:`ConfigError.render`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from enum import Enum
import math

from .policies.registry import SHIPPED


DEFAULT_POLICY = "auto3r"


class ScanMode(str, Enum):
    AUTO = "auto"        # the measured default: ScanConfig.auto_mode (fixed unless a choice can pay)
    ACTIVE = "active"    # start from a few views, add the policy's choices on a schedule
    FIXED = "fixed"      # train on ``views`` well-spread views, no selection


class Layout(str, Enum):
    SPHERE = "sphere"            # a Fibonacci sphere around the object
    HEMISPHERE = "hemisphere"    # its upper half (objects on a table)
    ROBOT = "robot"              # the poses an AgileX Piper arm's wrist camera reaches (core/robot)


class Capture(str, Enum):
    BLENDER = "blender"      # Cycles renders of the scene (every layout)
    TWIN = "twin"            # the digital twin: piper_sdk and pyrealsense2 against a simulated arm and D435
    REALSENSE = "realsense"  # a real Piper on a CAN port and a D435 on USB (core/robot/live.py)
    REPLAY = "replay"        # a recorded live session (--recording), replayed to the same scan


class Densify(str, Enum):
    AUTO = "auto"        # the quality preset's
    DEFAULT = "default"  # INRIA's clone / split / prune on screen gradients (max_gaussians caps it)
    MCMC = "mcmc"        # 3DGS-MCMC: Gaussians relocated within a fixed budget (cap_max)


class Switch(str, Enum):
    AUTO = "auto"        # the quality preset's
    ON = "on"
    OFF = "off"


class Quality(str, Enum):
    PREVIEW = "preview"
    STANDARD = "standard"
    HIGH = "high"
    ARTIST = "artist"
    HERO = "hero"


@dataclass(frozen=True)
class Preset:
    resolution: int     # square images, px
    iterations: int     # 3DGS training iterations
    samples: int        # Cycles samples per pixel
    stages: str = ""    # coarse-to-fine training (see parse_stages)
    densify_until: float = 0.5   # fraction of the budget with densification (INRIA: 15k of 30k)
    densify: str = "default"     # Densify: how the Gaussians grow
    antialias: bool = False      # Mip-Splatting's filters instead of the fixed dilation
    denoise: bool = False        # OpenImageDenoise on every capture


QUALITY_PRESETS = {
    Quality.PREVIEW: Preset(64, 1000, 8),       # a quick look (~20 s on 2 cores)
    Quality.STANDARD: Preset(128, 3000, 32),    # the default (~1.5 min on 2 cores)
    Quality.HIGH: Preset(256, 10000, 64),       # a GPU or patience
    # 512 px on a CPU: 128 px, then 256 px, 512 px for the last eighth (450 fewer 512 px
    # iterations than a fifth cost 0.05-0.07 dB). The default densification could not grow into
    # the fine stages (opaque clusters the views could not remove: docs/history.md); MCMC, with a
    # budget that follows the stage, and the anti-aliasing filters do: at 512 px the duck 33.66 dB
    # against 32.53, Suzanne 32.89 against 32.45 (docs/results.md, presets)
    # Denoised captures (2026-12-24): the duck's asset +0.19 dB against the same clean views, and the
    # held-out views themselves within 51.5 dB of a 512-sample render (bench/noise_ceiling.py); 16
    # samples with the guides denoised with the colour (capture.py) are within 47.7 dB of a
    # 64-sample render at 2.3 s a capture (bench/denoise_settings.py): the duck 8.3 min, not 13.4
    Quality.ARTIST: Preset(512, 6000, 16, "128@0,256@0.55,512@0.875", densify="mcmc", antialias=True,
                           denoise=True),
    # 1024 px, an asset seen close up: the artist recipe one stage further, with 16 samples (denoised)
    # so that a 1024 px capture costs about two 512 px ones at 32 rather than four
    Quality.HERO: Preset(1024, 8000, 16, "128@0,256@0.4,512@0.7,1024@0.9", densify="mcmc", antialias=True,
                         denoise=True),
}


def parse_stages(text: str) -> tuple:
    """'128@0,256@0.5,512@0.8' -> ((0.0, 128), (0.5, 256), (0.8, 512)): from that fraction of the
    budget on, train at that long side (0 or the capture size: as captured). '' or 'none': ()."""
    text = (text or "").strip().lower()
    if text in ("", "none"):
        return ()
    out = []
    for part in text.split(","):
        px, sep, frac = part.strip().partition("@")
        try:
            st = (float(frac), int(px))
        except ValueError:
            st = None
        if not sep or st is None or not (0 <= st[0] < 1) or st[1] < 0 or (0 < st[1] < 16):
            raise ConfigError(f"{{stages}}: {part.strip()!r} is not PX@FRACTION (a size of at least 16 px or 0, "
                              f"from a fraction 0 <= f < 1 of the budget), e.g. 128@0,256@0.5", ("stages",))
        out.append(st)
    fr = [f for f, _ in out]
    if fr != sorted(fr) or len(set(fr)) != len(fr):
        raise ConfigError("{stages}: the fractions must increase, e.g. 128@0,256@0.5,512@0.8", ("stages",))
    return tuple(out)


# upper bounds, each with its reason in validate()'s message
MAX_RESOLUTION = 4096
MAX_ITERATIONS = 1_000_000
MAX_SAMPLES = 4096
MAX_CANDIDATES = 4096
MAX_VIEWS = 1024
MAX_GAUSSIANS = 10_000_000
AUTO_GAUSSIANS_MIN = 8_000   # max_gaussians 0: this, or half a Gaussian per pixel where more
AUTO_VALIDATION_VIEWS = 8   # validation_views -1 on a Blender capture (docs/results.md §5: the estimate's error)

DEFAULT_OBJECT = "suzanne"   # the built-in target (a textured, subdivided Suzanne)

# Blender's bundled world HDRIs (datafiles/studiolights/world/NAME.exr)
HDRI_NAMES = ("city", "courtyard", "forest", "interior", "night", "studio", "sunrise", "sunset")


class ConfigError(ValueError):
    """A setting is invalid. ``template`` names settings as ``{field}``; :meth:`render` puts a
    front end's names in (``str(e)`` uses the field names themselves)."""

    def __init__(self, template: str, settings: tuple[str, ...]):
        self.template, self.settings = template, settings
        super().__init__(self.render())

    def render(self, names: dict[str, str] | None = None) -> str:
        if not self.settings:
            return self.template
        names = names or {}
        return self.template.format(**{s: names.get(s, s) for s in self.settings})


def _opt(default, help: str, **kw):
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class ScanConfig:
    """Every setting of a scan. ``resolution``, ``iterations`` and ``samples`` left at None take
    the ``quality`` preset's values, and ``mode`` auto its measured choice (:meth:`resolved`
    fills them in)."""

    # what the scan does
    mode: ScanMode = _opt(ScanMode.AUTO, "auto (the default): fixed where a capture is a cheap Blender render "
                          "(the sphere and hemisphere layouts: well-spread views measured as good as chosen ones "
                          "in half the time) and a planned tour on the robot (as good as chosen poses, in fewer "
                          "robot seconds); active for a stop target, a policy other than the default, "
                          "--uq-weights, --travel, --robot-budget or --path-frames; active: the policy chooses "
                          "the views, four at a time on a provisional reconstruction (--select-iterations, "
                          "--views-per-step); fixed: train on the views of the layout with no selection")
    policy: str = _opt(DEFAULT_POLICY, "next-best-view policy: auto3r (the default: the data-driven uncertainty "
                       "model where no captured view saw the surface, times how much the captured images disagree "
                       "with the render where they did), auto3r-paper (the paper's score alone), coverage (the "
                       "view farthest from the captured ones), fisherrf (Fisher information), random",
                       metavar="{" + ",".join(SHIPPED) + "}")
    uq_weights: str = _opt("", "Auto3R uncertainty-model weights (empty: the shipped ones)")
    views: int = _opt(40, "views to capture and train on (40: measured 1.0-1.4 dB above 20 at the same training "
                      "time, for 20 more captures; an active scan's budget)")
    initial_views: int = _opt(4, "views before the first selection: the first view (first_view), then farthest points")
    first_view: int = _opt(0, "the candidate the first views spread from (-1: one drawn from the seed, so every "
                           "seed, also of a policy without randomness, starts elsewhere)")
    # knowing when to stop (core/uncertainty/estimate.py)
    estimate: bool = _opt(True, "estimate the held-out quality at every selection and at the end "
                          "(predicted_psnr_mean in metrics.json): measured on the validation views, or without "
                          "them predicted by the uncertainty model (about a second each on a CPU)")
    validation_views: int = _opt(-1, "held-out views the scan captures for its own quality estimate and stop "
                                 "rule, never trained on, offered or reported (-1: 8 where a capture is a Blender "
                                 "render, 0 on a live camera; 0: the uncertainty model predicts the quality)")
    stop_at: float = _opt(0.0, "active: add no more views once the predicted held-out PSNR reaches this "
                          "many dB (0: never)")
    stop_gain: float = _opt(0.0, "active: add no more views once the last two views added less than this many "
                            "dB of predicted PSNR each, on average, and half the view budget is taken (0: never)")
    # where the cameras are
    candidates: int = _opt(64, "candidate viewpoints the policy chooses from (the paper uses 256); on the "
                           "sphere and hemisphere the pool starts with fixed mode's views for the budget (the "
                           "plan): the first views are the plan's, and each plan view's cell (the cameras within "
                           "half the plan's spacing of it) takes one view")
    layout: Layout = _opt(Layout.SPHERE, "candidate layout: a sphere, the upper hemisphere for objects "
                          "on a table, or robot: the poses a Piper arm's wrist camera reaches")
    distance: float = _opt(0.0, "camera distance from the object's centre (0: fit the object in the view)")
    eval_views: int = _opt(16, "held-out views, never trained on or offered for selection (0: none)")
    object_size: float = _opt(0.0, "scale the object the scan loads (the built-in one or a mesh file) so "
                              "its bounding sphere is this wide, in scene units (0: as it is)")
    # the robot arm (layout robot; scene units are metres)
    robot_distance: float = _opt(0.3, "robot: horizontal distance (m) from the arm's base axis to the object's "
                                 "centre")
    robot_height: float = _opt(0.0, "robot: height (m) of the object's lowest point above the table")
    robot_mount: str = _opt("0 0 10 0 0 0", "robot: the wrist camera on the flange, 'x y z roll pitch yaw' "
                            "(mm, degrees; the optical axis along the flange's z at 0 0 0)")
    robot_roll: float = _opt(180.0, "robot: the camera's roll about its optical axis may be up to this far "
                             "(degrees) from upright (180: free, 0: always upright)")
    robot_speed: float = _opt(0.5, "robot: fraction of the arm's velocity and acceleration limits a move uses")
    travel: float = _opt(0.0, "travel-aware selection, every policy (robot): a view this many robot seconds "
                         "away counts half its score (0: the plain argmax)")
    robot_budget: float = _opt(0.0, "robot: the scan adds no view whose move would end past this many robot "
                               "seconds (0: no budget, the views count)")
    path_frames: int = _opt(0, "path mode, the paper's Auto3R-extension (robot): score whole paths to the "
                            "nearest candidates from frames rendered along them, then capture this many "
                            "frames along the best, the last at the view (0: one view per move)")
    path_candidates: int = _opt(0, "path mode: candidate paths scored at each move, the nearest in move time "
                                "(0: a path to every reachable candidate)")
    # live capture (layout robot): a real or simulated arm and camera instead of Blender renders
    capture: Capture = _opt(Capture.BLENDER, "where the views come from: blender (Cycles renders), twin (the "
                            "digital twin: piper_sdk and pyrealsense2 driving a simulated arm and D435 that Cycles "
                            "renders for), realsense (a real Piper arm and D435; see docs/robot.md), replay (a "
                            "session recorded by a live scan, --recording)")
    recording: str = _opt("", "live capture: the folder a live scan records its frames and joints into "
                          "(default OUT/recording); replay: the recording to replay")
    calibration: str = _opt("", "robot: the calibration file auto3r calibrate wrote: the camera mount, and the "
                            "object where the board's centre was (empty: --robot-mount, --robot-distance and "
                            "--robot-height as given)")
    can_port: str = _opt("can0", "realsense: the arm's CAN port")
    pose_refine: Switch = _opt(Switch.AUTO, "learn a small correction of each view's camera pose while training "
                               "(experimental; auto: off: measured on the digital twin it moved exact poses too, "
                               "and calibrating the mount helped more; on: try it on a live scan)")
    # how well
    quality: Quality = _opt(Quality.STANDARD, "preset of resolution, iterations and samples: preview "
                            "(64 px, 1000, 8), standard (128 px, 3000, 32), high (256 px, 10000, 64), artist "
                            "(512 px, 6000, 16, coarse-to-fine, MCMC densification, anti-aliasing, denoised "
                            "captures; about 8 minutes on 2 quiet CPU cores), hero (1024 px, 8000, 16, the same "
                            "recipe one stage further; about 35 minutes)")
    resolution: int | None = _opt(None, "image size in px (default: the quality preset's)")
    iterations: int | None = _opt(None, "training iterations (default: the quality preset's)")
    samples: int | None = _opt(None, "Cycles samples per pixel (default: the quality preset's)")
    stages: str | None = _opt(None, "coarse-to-fine training, 'PX@FRACTION,...': from that fraction of the "
                              "iterations on, train at that size (e.g. 128@0,256@0.55,512@0.8); none: the capture "
                              "size throughout (default: the quality preset's; artist: 128@0,256@0.55,512@0.875, hero: "
                              "128@0,256@0.4,512@0.7,1024@0.9)",
                              type=str)
    hdri: str = _opt("courtyard", "Blender world HDRI: city courtyard forest interior night studio "
                     "sunrise sunset")
    init_points: int = _opt(5000, "random initial Gaussians inside the object's bounds")
    max_gaussians: int = _opt(0, "the default densification stops at this many Gaussians (0: sized to the "
                              "resolution, half a Gaussian per pixel of a square capture, at least 8,000: 8,192 "
                              "at 128 px, where it measured 0.2-0.4 dB above no budget in 0.6 times the time)")
    densify: Densify = _opt(Densify.AUTO, "how the Gaussians grow: auto (the quality preset's: mcmc for artist and hero, "
                            "else default), default (INRIA's clone, split and prune on screen gradients, up to "
                            "max_gaussians) or mcmc (3DGS as Markov chain Monte Carlo: nearly transparent Gaussians "
                            "moved onto opaque ones and a twentieth more added every refinement up to cap_max, with "
                            "noise on their positions)")
    cap_max: int = _opt(0, "densify mcmc: the Gaussian budget (0: one Gaussian per 8 pixels of a view, e.g. "
                        "32,768 at 512 px, at least init_points); coarse to fine, each stage holds its share of "
                        "the pixels")
    antialias: Switch = _opt(Switch.AUTO, "Mip-Splatting's anti-aliasing (a 3D smoothing filter from the views' "
                             "sampling rates and a 2D mip filter) instead of a fixed 0.3 px^2 dilation, so the asset "
                             "looks the same at any size and in any viewer: auto (the quality preset's: on for "
                             "artist and hero), on or off")
    denoise: Switch = _opt(Switch.AUTO, "OpenImageDenoise every capture (about a second a view on a CPU): the "
                           "views, held-out ones included, come out nearer the clean image than 32 samples give "
                           "(auto: the quality preset's; on or off)")
    warmup: int = _opt(300, "no view is added before this iteration (capped at a quarter of the budget)")
    select_iterations: int = _opt(-1, "active: choose the views on a provisional reconstruction of this many "
                                  "iterations, then train a fresh one for --iterations on all of them (-1, auto: "
                                  "half of --iterations, except with a stop target or on the robot layout, where it "
                                  "is 0; 0: one reconstruction, the views added while it trains)")
    views_per_step: int = _opt(0, "active: views each selection adds, the best-scored one and then each next the "
                               "best after damping the candidates near the ones just picked: this many times fewer "
                               "selections, so about as many times less time choosing (0, auto: 4 in a two-phase "
                               "scan, else 1; above 1 not on the robot layout)")
    seed: int = _opt(0, "random seed (initialisation, the random policy)")
    # bookkeeping
    eval_each_step: bool = _opt(True, "evaluate the held-out views at every selection step (the curve)")
    eval_every: int = _opt(0, "also evaluate every this many iterations (0: never)")
    checkpoint_every: int = _opt(1000, "write the training checkpoint every this many iterations (0: "
                                 "only at the end)")

    def __post_init__(self):
        for f in fields(self):  # enums accept their values ("fixed", "HEMISPHERE")
            v = getattr(self, f.name)
            if isinstance(f.default, Enum) and isinstance(v, str) and not isinstance(v, Enum):
                try:
                    setattr(self, f.name, type(f.default)(v.lower()))
                except ValueError:
                    choices = ", ".join(m.value for m in type(f.default))
                    raise ConfigError(f"{{{f.name}}} must be one of {choices}, not {v!r}", (f.name,)) from None

    @property
    def preset(self) -> Preset:
        return QUALITY_PRESETS[self.quality]

    def resolved(self) -> "ScanConfig":
        """A copy with resolution, iterations, samples, stages, densify, antialias and denoise taken
        from the preset where unset (or auto), mode auto made concrete (:meth:`auto_mode`) and pose_refine
        off unless asked for."""
        p = self.preset
        mode = self.auto_mode() if self.mode is ScanMode.AUTO else self.mode
        densify = Densify(p.densify) if self.densify is Densify.AUTO else self.densify
        antialias = (Switch.ON if p.antialias else Switch.OFF) if self.antialias is Switch.AUTO else self.antialias
        denoise = (Switch.ON if p.denoise else Switch.OFF) if self.denoise is Switch.AUTO else self.denoise
        # measured on the twin (docs/results.md): the refinement moves exact poses too, and on the
        # duck it cost more than the pose errors it corrects; calibration is what helps: opt-in
        pose_refine = Switch.OFF if self.pose_refine is Switch.AUTO else self.pose_refine
        side = self.resolution or p.resolution
        max_gaussians = self.max_gaussians or max(AUTO_GAUSSIANS_MIN, side * side // 2, self.init_points)
        select_iterations, views_per_step = self._selection_recipe(mode, self.iterations or p.iterations)
        return replace(self, mode=mode, densify=densify, antialias=antialias, pose_refine=pose_refine,
                       denoise=denoise, max_gaussians=max_gaussians, select_iterations=select_iterations,
                       views_per_step=views_per_step,
                       **{k: getattr(p, k) if getattr(self, k) is None else getattr(self, k)
                          for k in ("resolution", "iterations", "samples", "stages")})

    def _selection_recipe(self, mode: ScanMode, iterations: int) -> tuple[int, int]:
        """(select_iterations, views_per_step) with auto (-1, 0) made concrete. Measured at 40 views
        (docs/results.md, planned or active): choosing on a provisional reconstruction of half the
        budget, four views a selection, then training afresh on them is level with well-spread views
        on held-out meshes and a little ahead on the development objects, in about twice their time
        (the one-phase scan was 0.3 dB behind them). Not measured with a stop target (its estimate
        would judge the provisional reconstruction) nor on the robot (one pick a move): one phase,
        one view a step there."""
        if mode is not ScanMode.ACTIVE:     # explicit values stay, for validate() to refuse
            return max(self.select_iterations, 0), max(self.views_per_step, 1)
        robot = self.layout is Layout.ROBOT
        select = self.select_iterations
        if select == -1:
            select = 0 if (self.stop_at or self.stop_gain or robot) else iterations // 2
        return select, self.views_per_step or (4 if select > 0 and not robot else 1)

    def auto_mode(self) -> ScanMode:
        """What ``mode`` auto means for these settings. Measured (docs/results.md, planned or active):
        fixed mode's lattice of the N views, trained from the start, is ahead of the active scan
        (started from that lattice, one view per lattice view's cell) on five held-out real meshes
        at 8, 12 and 40 views (+0.11, +0.16 and +0.02 dB mean; 150, 50 and 50 pairs) in about 0.6
        times its wall time, and 40 views add 1.0-1.4 dB over 20 in the same training time (the
        views default); on the robot a planned tour of spread reachable poses
        is level with selection on held-out meshes (-0.04 dB, 25 pairs) in 7.6 fewer robot
        seconds. So selection is used only where it is asked for: an early stop from the
        estimate, a named policy or uncertainty model, the two-phase selection, or the robot's
        travel-aware, budgeted or path selection."""
        if (self.stop_at or self.stop_gain or self.select_iterations > 0 or self.views_per_step > 1
                or self.policy != DEFAULT_POLICY
                or self.uq_weights or self.travel or self.robot_budget or self.path_frames):
            return ScanMode.ACTIVE
        return ScanMode.FIXED

    @property
    def validation_count(self) -> int:
        """The validation views this scan captures (``validation_views`` -1 resolved)."""
        if self.validation_views >= 0:
            return self.validation_views
        return AUTO_VALIDATION_VIEWS if self.capture is Capture.BLENDER else 0

    @property
    def plan_size(self) -> int:
        """Active scans on the sphere and hemisphere: the pool's first cameras are the plan, fixed
        mode's views for the budget (a lattice of ``views``); the first views are taken from it,
        and each plan view's cell takes one view (docs/results.md: at 8 views on held-out meshes
        +0.28 dB mean and +0.79 worst 5 % over the candidates alone); 0 otherwise."""
        c = self.resolved()
        return c.views if c.mode is ScanMode.ACTIVE and c.layout is not Layout.ROBOT else 0

    @property
    def pool_size(self) -> int:
        """Cameras of the layout: the plan and the candidates, or in fixed mode the training views."""
        c = self.resolved()
        return c.views if c.mode is ScanMode.FIXED else c.plan_size + c.candidates

    def validate(self) -> "ScanConfig":
        """Raise :class:`ConfigError` naming the first invalid setting; returns self."""
        self._check_types()
        c = self.resolved()
        active = c.mode is ScanMode.ACTIVE
        checks = [(c.views >= 1, "{views} must be at least 1", ("views",)),
                  (c.eval_views >= 0, "{eval_views} must be at least 0", ("eval_views",)),
                  (-1 <= c.validation_views <= MAX_VIEWS, f"{{validation_views}} must be -1 (auto), 0 or up to "
                   f"{MAX_VIEWS}", ("validation_views",)),
                  (c.resolution >= 16, "{resolution} must be at least 16 px", ("resolution",)),
                  (c.resolution <= MAX_RESOLUTION, f"{{resolution}} must be at most {MAX_RESOLUTION} px (every "
                   f"view is held in memory: {MAX_RESOLUTION} px takes 320 MB a view, and Cycles on the CPU takes "
                   f"minutes for each)", ("resolution",)),
                  (c.iterations >= 1, "{iterations} must be at least 1", ("iterations",)),
                  (c.iterations <= MAX_ITERATIONS, f"{{iterations}} must be at most {MAX_ITERATIONS:,} (the "
                   f"reference 3DGS recipe converges in 30,000)", ("iterations",)),
                  (c.samples >= 1, "{samples} must be at least 1", ("samples",)),
                  (c.samples <= MAX_SAMPLES, f"{{samples}} must be at most {MAX_SAMPLES} (more adds render time, "
                   f"not quality)", ("samples",)),
                  (c.candidates >= 1, "{candidates} must be at least 1", ("candidates",)),
                  (c.candidates <= MAX_CANDIDATES, f"{{candidates}} must be at most {MAX_CANDIDATES} (every selection "
                   f"renders and scores each candidate)", ("candidates",)),
                  (c.views <= MAX_VIEWS, f"{{views}} must be at most {MAX_VIEWS} (each is captured and held in "
                   f"memory)", ("views",)),
                  (c.eval_views <= MAX_VIEWS, f"{{eval_views}} must be at most {MAX_VIEWS}", ("eval_views",)),
                  (c.max_gaussians <= MAX_GAUSSIANS, f"{{max_gaussians}} must be at most {MAX_GAUSSIANS:,} (about "
                   f"{MAX_GAUSSIANS * 1000 // 2**30} GB for the Gaussians and their optimiser state)", ("max_gaussians",)),
                  (c.distance >= 0 and math.isfinite(c.distance), "{distance} must be 0 (fit) or positive",
                   ("distance",)),
                  (c.init_points >= 1, "{init_points} must be at least 1", ("init_points",)),
                  (c.max_gaussians >= c.init_points, "{max_gaussians} must be at least {init_points}",
                   ("max_gaussians", "init_points")),
                  (c.cap_max >= 0, "{cap_max} must be 0 (sized to the resolution) or positive", ("cap_max",)),
                  (c.cap_max == 0 or c.cap_max >= c.init_points, "{cap_max} must be at least {init_points} (the "
                   "Gaussians training starts from), or 0 (sized to the resolution)", ("cap_max", "init_points")),
                  (c.cap_max <= MAX_GAUSSIANS, f"{{cap_max}} must be at most {MAX_GAUSSIANS:,} (about "
                   f"{MAX_GAUSSIANS * 1000 // 2**30} GB for the Gaussians and their optimiser state)", ("cap_max",)),
                  (c.cap_max == 0 or c.densify is Densify.MCMC, "{cap_max} is the budget of {densify} mcmc: set "
                   "{densify} to mcmc, or leave {cap_max} at 0 ({max_gaussians} caps the default densification)",
                   ("cap_max", "densify", "max_gaussians")),
                  (c.warmup >= 0 and c.eval_every >= 0 and c.checkpoint_every >= 0,
                   "{warmup}, {eval_every} and {checkpoint_every} must be at least 0",
                   ("warmup", "eval_every", "checkpoint_every")),
                  (-1 <= self.select_iterations and c.select_iterations <= MAX_ITERATIONS
                   and (active or not c.select_iterations),
                   f"{{select_iterations}} must be -1 (auto), 0 (one phase) or up to {MAX_ITERATIONS:,}, and above "
                   f"0 is for {{mode}} active only", ("select_iterations", "mode")),
                  (self.views_per_step >= 0 and (active or c.views_per_step == 1),
                   "{views_per_step} must be 0 (auto) or more, and above 1 is for {mode} active only",
                   ("views_per_step", "mode")),
                  (c.views_per_step == 1 or c.layout is not Layout.ROBOT,
                   "{views_per_step} above 1 is for the sphere and hemisphere {layout}: the arm's moves are "
                   "planned one pick at a time", ("views_per_step", "layout")),
                  (not active or 1 <= c.initial_views <= c.views,
                   "{initial_views} must be between 1 and {views}", ("initial_views", "views")),
                  (not active or -1 <= c.first_view < c.pool_size,
                   f"{{first_view}} must be -1 (drawn from the seed) or a camera of the pool (below {c.pool_size})",
                   ("first_view",)),
                  (not active or c.plan_size or c.candidates >= c.views,
                   f"{c.candidates} {{candidates}} cannot provide {c.views} {{views}}: raise {{candidates}} "
                   f"or lower {{views}}", ("candidates", "views"))]
        for ok, template, names in checks:
            if not ok:
                raise ConfigError(template, names)
        if not (0 <= c.stop_at <= 100 and 0 <= c.stop_gain <= 100):
            raise ConfigError("{stop_at} and {stop_gain} must be 0 (off) or a positive number of dB",
                              ("stop_at", "stop_gain"))
        if (c.stop_at or c.stop_gain) and not (active and c.estimate):
            raise ConfigError("{stop_at} and {stop_gain} end an active scan early from the quality estimate: they "
                              "need {mode} active and {estimate} on", ("stop_at", "stop_gain", "mode", "estimate"))
        if not (math.isfinite(c.object_size) and c.object_size >= 0):
            raise ConfigError("{object_size} must be 0 (as it is) or positive", ("object_size",))
        parse_stages(c.stages)
        self._check_robot(c, active)
        if c.hdri not in HDRI_NAMES:
            raise ConfigError(f"{{hdri}} must be one of {', '.join(HDRI_NAMES)}, not {c.hdri!r}", ("hdri",))
        if active:
            self._check_active(c)
        return self

    @staticmethod
    def _check_active(c: "ScanConfig") -> None:
        """An active scan's policy name and view schedule."""
        from .policies import available_policies, check_name
        from .policies.registry import MOVED
        try:
            check_name(c.policy)        # a deprecated name warns once, in one line
        except ValueError:
            moved = " (a research variant, run only by the benchmarks: bench/active.py)" if c.policy in MOVED else ""
            raise ConfigError(f"{{policy}} must be one of {', '.join(available_policies())}, "
                              f"not {c.policy!r}{moved}", ("policy",)) from None
        from .schedule import view_schedule
        name = "select_iterations" if c.select_iterations else "iterations"
        try:
            view_schedule(c.select_iterations or c.iterations, c.initial_views, c.views, warmup=c.warmup)
        except ValueError:
            raise ConfigError(f"{c.select_iterations or c.iterations} {{{name}}} are too few to add "
                              f"{c.views - c.initial_views} views; raise {{{name}}}", (name,)) from None

    @staticmethod
    def _check_robot(c: "ScanConfig", active: bool) -> None:
        robot = c.layout is Layout.ROBOT
        checks = [(0 < c.robot_speed <= 1, "{robot_speed} must be more than 0 and at most 1", ("robot_speed",)),
                  (0 <= c.robot_roll <= 180, "{robot_roll} must be between 0 and 180 degrees", ("robot_roll",)),
                  (c.robot_distance > 0, "{robot_distance} must be positive", ("robot_distance",)),
                  (c.travel >= 0, "{travel} must be 0 (off) or positive", ("travel",)),
                  (c.robot_budget >= 0, "{robot_budget} must be 0 (no budget) or positive", ("robot_budget",)),
                  (0 <= c.path_frames <= 16, "{path_frames} must be between 0 and 16", ("path_frames",)),
                  (c.path_candidates >= 0, "{path_candidates} must be 0 (every candidate) or more", ("path_candidates",))]
        for ok, template, names in checks:
            if not ok:
                raise ConfigError(template, names)
        for name in ("travel", "robot_budget", "path_frames"):
            if getattr(c, name) and not robot:
                raise ConfigError(f"{{{name}}} needs the arm's move times: set {{layout}} to robot",
                                  (name, "layout"))
        if (c.travel or c.robot_budget or c.path_frames) and not active:
            raise ConfigError("{travel}, {robot_budget} and {path_frames} choose views: they need {mode} active",
                              ("travel", "robot_budget", "path_frames", "mode"))
        if robot:
            from ..robot.piper import CameraMount, MountError
            try:
                CameraMount.parse(c.robot_mount).check()
            except MountError as e:
                raise ConfigError(f"{{robot_mount}}: {e}", ("robot_mount",)) from None
        ScanConfig._check_capture(c, robot)

    @staticmethod
    def _check_capture(c: "ScanConfig", robot: bool) -> None:
        """A live or replayed capture: the robot layout, a recording to replay."""
        if c.capture is Capture.BLENDER:
            return
        if not robot:
            raise ConfigError(f"{{capture}} {c.capture.value} drives the arm: set {{layout}} to robot",
                              ("capture", "layout"))
        if c.capture is Capture.REPLAY and not c.recording:
            raise ConfigError("{capture} replay needs {recording}: the folder a live scan recorded",
                              ("capture", "recording"))
        if c.capture is Capture.REALSENSE and c.eval_views:
            raise ConfigError("a real camera has no ground truth for held-out views: set {eval_views} to 0 "
                              "(the scan's own estimate still reports its quality)", ("eval_views", "capture"))
        if c.capture is Capture.REALSENSE and c.validation_count:
            raise ConfigError("a real camera cannot capture the validation views (they look from all around; "
                              "the poses the arm reaches see its side only, and read 9-12 dB high on the twin): "
                              "set {validation_views} to 0 or -1 (the uncertainty model then estimates the "
                              "quality)", ("validation_views", "capture"))

    def _check_types(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            want = type(f.default) if f.default is not None else f.metadata.get("type", int)
            if v is None and f.default is None:
                continue
            if want is float and isinstance(v, int) and not isinstance(v, bool):
                continue
            if isinstance(f.default, Enum):
                if isinstance(v, type(f.default)):
                    continue
                choices = ", ".join(m.value for m in type(f.default))
                raise ConfigError(f"{{{f.name}}} must be one of {choices}, not {v!r}", (f.name,))
            if isinstance(v, want) and not (want is int and isinstance(v, bool)):
                if want is float and not math.isfinite(v):
                    raise ConfigError(f"{{{f.name}}} must be a finite number, not {v!r}", (f.name,))
                continue
            kind = {int: "a whole number", float: "a number", str: "text", bool: "true or false"}[want]
            raise ConfigError(f"{{{f.name}}} must be {kind}, not {v!r}", (f.name,))

    def to_dict(self) -> dict:
        return {k: (v.value if isinstance(v, Enum) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ScanConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


_FIELDS = tuple(f.name for f in fields(ScanConfig))
_dataclass_init = ScanConfig.__init__


def _init(self, *args, **kw):
    unknown = [k for k in kw if k not in _FIELDS]
    if unknown or len(args) > len(_FIELDS):
        what = f"unknown setting {unknown[0]!r}" if unknown else f"{len(args)} positional settings"
        raise ConfigError(f"{what}; the settings are {', '.join(_FIELDS)}", ())
    _dataclass_init(self, *args, **kw)


_init.__doc__, _init.__wrapped__ = _dataclass_init.__doc__, _dataclass_init
ScanConfig.__init__ = _init


def cli_flag(name: str) -> str:
    """The command line's name for a setting: ``eval_views`` -> ``--eval-views``."""
    return "--" + name.replace("_", "-")

