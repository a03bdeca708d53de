"""Render and compare through the sensor's smear, for parts whose seen faces are all edges.

A time-of-flight pixel near a depth step returns a blend of the surfaces in its footprint. Where a
part shows the camera only narrow faces high above the belt (a bracket lying on its side: two
5-6 mm strips 50 mm up) the blend is the whole observation: at 2 mm of smear the middle of a 9 px
strip keeps ~78 % of its height, no pixel of it is a clean surface return, and the surface fit
and verify.compare_depth (which leave out the pixels next to a rendered step) have nothing left to
judge by. Such a segment is rejected by the normal path even at its true pose.

Here the observation is predicted instead: the model rendered over the belt at the pose, blurred
by a Gaussian of the sensor's smear width, is compared with every return in a window around the
part. Measured on time-of-flight brackets on their side, the true pose explains 96 % of the
returns above the belt; 0.5 mm or 1 deg off, 78-93 %. The blur width is sharp too: its true
value is the best, and 20 % off costs 5 points. So the pose (across the belt and about its normal;
height and tilt come from the face it lies on) and the blur width are fitted by Gauss-Newton on a
robust cost, from the normal path's best poses, and accepted only if the prediction explains the
window and no other pose (another start, a near-symmetric twin) explains it about as well.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage

from perception.coarse import same_pose
from perception.geometry import (
    invert,
    plane_depth,
    plane_in_camera,
    rotation_about,
    transform_points,
)
from perception.models import near_symmetries, nearest_rest_facet, rest_facet_normals
from perception.preprocess import grown
from perception.types import Camera, PartModel, Plane
from perception.verify import (
    AMBIGUOUS,
    Verdict,
    half_turned_on_belt,
    render_model,
    render_window,
    seen_alike_half_turn,
)

# The smear's 20-80 % rise spans 1.683 sigma of a Gaussian (2 x 0.8416): the edge band measured
# at tall steps (preprocess.estimate_edge_band_px, one pixel plus that rise) gives the first sigma.
RISE_SIGMAS = 1.683
MIN_SIGMA_PX, SIGMA_RANGE = 1.0, 2.5  # the fitted blur stays within [1 px, 2.5 x the first guess]
MIN_BAND_PX = 3  # a frame whose mixed pixels reach less far is judged by verify alone
# Only a part that shows the camera surface well above the depth tolerance is judged here: a plate
# 4-5 mm high is within 3 sigma (4.5 mm) of the belt, so its prediction is an inlier wherever it
# is put. Rendered model pixels at least TALL_MM above the belt, at least (a bracket standing on
# its flange shows ~800 on the top edge of its base, 80 mm up):
TALL_MM, MIN_TALL_PIXELS = 15.0, 300
BLUR_REACH_SIGMAS = 2.5  # another segment's smear reaches this far (the blur is cut at 2 sigma)
WINDOW_MARGIN_SIGMAS = 3.0  # the window reaches this far past the model (the blur's tail) ...
WINDOW_MARGIN_PX = 8  # ... and this much more (room for the pose to move)
STARTS = 3  # distinct poses from the normal path refined here, best first
SAME_START_MM, SAME_START_DEG = 2.0, 2.0  # starts this close are one start
SAME_POSE_MM, SAME_POSE_DEG = 1.0, 1.0  # fits this close are one pose (not rivals)
ITERATIONS = 10
# Starts after the first are fitted this many iterations, and on only if they come within the gap
# of the best fit's inlier ratio: measured on brackets on their side, the starts that were not the
# part ended 0.6-0.9 below it after the full fit.
SCREEN_ITERATIONS, SCREEN_GAP = 3, 0.3
STEP_PX = 0.1  # the blur width's numerical derivative step
CONVERGED = np.array([0.02, 0.02, 0.02, 0.02])  # mm, mm, deg, px: a step this small ends the fit
# A step that raised the cost is tried again with at least this damping (about half the step).
# Levenberg's tenfold alone starts from the ~1e-6 a converging fit has decayed to, and shortens
# the step by under a percent: time-of-flight brackets rendered the same failing step four times
# at the end of most polishes, 13 of their 73 ms (14 polishes, seed 0), for poses 0.002 mm apart.
RETRY_DAMPING = 1.0
# The step's direction needs far fewer pixels than the cost: the pose's derivatives are taken on
# every second pixel of every second row (a quarter), the cost on all of them.
JACOBIAN_STRIDE = 2
CAUCHY_SIGMAS = 3.0  # robust scale: flying pixels (1 % of returns) and dropouts weigh little
MAX_SHIFT_MM = 8.0  # a pose that wanders farther than this from its start is not the start's part
# Acceptance, measured over the fits this path made on 200 single time-of-flight scenes each of
# seeds 0 and 1, and 50 clutter scenes each of seeds 0-2: the fits within 1 mm / 1 deg of a true
# pose explained 0.913-0.98 of the returns above the belt (single), 0.86-0.93 (clutter, next to
# neighbours), with 0.3-2.3 % seen through; every other fit at most 0.80, with 18 % or more seen
# through. (Measured before a neighbour seen in front of the prediction was left out, see _scores:
# that only drops returns where another segment hides the part, which raised two true poses
# next to a neighbour from 0.83 and 0.88 to above the limit.)
MIN_INLIER_RATIO = 0.90
MAX_SEE_THROUGH = 0.02
MAX_RMSE_SIGMAS = 1.5  # inlier rmse over the depth noise (true poses: 1.16-1.23)
MIN_COMPARED_PIXELS = 300
MAX_TRUNCATION = 0.02  # share of the model outside the image (as verify.Limits)
# ... and the prediction must explain most of the segment it was matched on: the fits within 1 mm
# / 1 deg of a true pose explained 0.885-0.993 of their segments' returns (time-of-flight clutter,
# seed 0: 40 frames of demo parts, 50 of a thin Z bracket), the two Z brackets accepted beside
# distractors, where there was none, 0.74. One that explains less is carved at its silhouette
# instead (detect._FrameMatcher._carve_by_smeared), and judged again on that piece.
MIN_FITNESS = 0.85
AMBIGUITY_MARGIN = 0.02  # inlier ratio another pose must come within to make the pose ambiguous
# The returns judged are those above the belt in the prediction or in the observation; the
# observation's height taken as the median of SEEN_ABOVE_MEDIAN_PX x SEEN_ABOVE_MEDIAN_PX pixels.
# The window holds ~10^4 belt returns, and 1 % of returns fly (half of them toward the camera):
# ~60 picked for lying above the belt, every one an outlier. Over a flat bracket's 7000 returns
# judged that is under 1 %; over a Z bracket on its side (two 3 mm strips, ~1400) it was 4-7 %,
# and its true poses in time-of-flight clutter explained 0.90-0.94 of them (seed 0, scene 5),
# 0.96-0.99 without. (The acceptance figures above were measured with them.)
SEEN_ABOVE_MEDIAN_PX = 3
SOURCE = "smeared"


def applies(edge_band_px: int, noisy: bool) -> bool:
    """Does the frame's sensor smear tall steps enough for a segment to need this path?"""
    return noisy and edge_band_px >= MIN_BAND_PX


def first_sigma_px(edge_band_px: int) -> float:
    """The blur width (px) the fit starts from, and whose SIGMA_RANGE multiple bounds it."""
    return max(MIN_SIGMA_PX, (edge_band_px - 1) / RISE_SIGMAS)


@dataclass(frozen=True)
class Window:
    """A fixed image window (end exclusive): everything one part's prediction is compared over."""

    u0: int
    v0: int
    u1: int
    v1: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.v1 - self.v0, self.u1 - self.u0


@dataclass(frozen=True, eq=False)
class SmearFit:
    T_base_part: np.ndarray
    sigma_px: float
    scores: dict[str, float]
    window: Window
    explained: np.ndarray  # (window) bool: returns the prediction explains within tolerance
    start_centre: np.ndarray  # where the model's centroid started (base frame)


class _Scene:
    """The observation in one window, the belt behind it, and how a pose is moved on the belt."""

    def __init__(self, depth, camera, T_base_camera, plane, window, blocked, noise_mm, blocked_reach_px):
        self.camera, self.T_base_camera, self.plane, self.window = camera, T_base_camera, plane, window
        self.T_camera_base = invert(T_base_camera)
        sl = (slice(window.v0, window.v1), slice(window.u0, window.u1))
        self.observed = np.asarray(depth[sl], dtype=np.float64)
        self.belt = plane_depth(plane_in_camera(plane, T_base_camera), camera, window.u0, window.v0, window.shape)
        self.valid = np.isfinite(self.observed) & np.isfinite(self.belt)
        # another segment's pixels, and those its smear reaches, are not this part's to predict,
        # unless the model lies on them (a fragment of the same part: a bracket standing on its
        # flange shows the top edge of its base, 80 mm up, as a segment of its own)
        self.near_others = np.zeros_like(self.valid)
        # what lies around the model: the belt, but on another segment's pixels what the camera
        # saw there (a touching neighbour's smear reaches into this part's strips; predicted over
        # the belt, a true pose next to a tall neighbour explained only 0.83-0.88 of its returns)
        self.backdrop = self.belt.copy()
        if blocked is not None and blocked[sl].any():
            self.near_others = grown(blocked[sl], blocked_reach_px)
            seen = blocked[sl] & self.valid
            self.backdrop[seen] = np.minimum(self.observed[seen], self.belt[seen])
        self.noise_mm = noise_mm
        self.grid = np.zeros(self.valid.shape, dtype=bool)
        self.grid[::JACOBIAN_STRIDE, ::JACOBIAN_STRIDE] = True
        # in-plane axes of the belt, for moving a pose across it
        up = plane.normal / np.linalg.norm(plane.normal)
        e1 = np.cross(up, [0.0, 1.0, 0.0] if abs(up[0]) > 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        self.axes = (e1, np.cross(up, e1), up)
        # what normal_equations' compiled pass takes of the camera and the belt (fixed per window):
        # the intrinsics (principal point in window pixels) and camera-to-base rotation and origin,
        R_cb = np.ascontiguousarray(self.T_camera_base[:3, :3])
        self._camera_terms = (float(camera.fx), float(camera.fy), float(camera.cx - window.u0),
                              float(camera.cy - window.v0), np.ascontiguousarray(T_base_camera[:3, :3]),
                              np.ascontiguousarray(T_base_camera[:3, 3]))
        # and the belt normal, base-to-camera rotation and the two shifts' motion in the camera frame
        shifts = np.ascontiguousarray(np.stack([R_cb @ e1, R_cb @ self.axes[1]]))
        self._belt_terms = (np.asarray(up, dtype=np.float64), R_cb, shifts)

    def moved(self, T0: np.ndarray, centre: np.ndarray, p: np.ndarray) -> np.ndarray:
        """T0 shifted by (p[0], p[1]) mm across the belt and turned p[2] deg about its normal
        through `centre` (base frame)."""
        e1, e2, up = self.axes
        R = rotation_about(up, np.radians(p[2]))[:3, :3]
        T = T0.copy()
        T[:3, :3] = R @ T0[:3, :3]
        T[:3, 3] = R @ (T0[:3, 3] - centre) + centre + p[0] * e1 + p[1] * e2
        return T

    def unblurred(self, model: PartModel, T_base_part: np.ndarray) -> np.ndarray:
        """The depth the camera would see without smear: the model over its backdrop (rendered
        only where the model projects, the rays elsewhere miss it). The model's pixels are those
        where this differs from the backdrop (model_pixels)."""
        w = self.window
        r = render_model(model, self.T_camera_base @ T_base_part, self.camera, incidence=False)
        sharp = self.backdrop.copy()
        if not r.depth.size:
            return sharp
        h, wd = r.depth.shape
        a0, b0 = max(r.v0, w.v0), max(r.u0, w.u0)
        a1, b1 = min(r.v0 + h, w.v1), min(r.u0 + wd, w.u1)
        if a1 > a0 and b1 > b0:
            sl = (slice(a0 - w.v0, a1 - w.v0), slice(b0 - w.u0, b1 - w.u0))
            model_depth = r.depth[a0 - r.v0 : a1 - r.v0, b0 - r.u0 : b1 - r.u0]
            hit = model_depth < self.belt[sl]  # (a miss is inf)
            sharp[sl][hit] = model_depth[hit]
        return sharp

    def model_pixels(self, sharp: np.ndarray) -> np.ndarray:
        """Where the model lies in a rendering of unblurred's."""
        return sharp != self.backdrop

    def normal_equations(self, predicted, compared, centre, blur_column, r, w, pose_fixed: bool):
        """The Gauss-Newton normal equations (H 4 x 4, g 4) of the residuals r = observed -
        predicted at the `compared` pixels (in their row-major order), weights w, over (shift
        along e1, e2 [mm], turn about the belt normal through `centre` [deg], blur width [px]).
        The pose's columns are those of the prediction moved in the image by the motion of what
        each pixel sees (per mm of shift, per degree of turn). They are taken only where the
        prediction changes across the image (the part and its blur's reach; the belt elsewhere
        is flat), on every JACOBIAN_STRIDE-th pixel of every JACOBIAN_STRIDE-th row (grid). The
        blur width's column is given. (One compiled pass: as numpy, the motion, the gradient and
        the products took a fifth of the fit.)"""
        return _normal_equations(np.ascontiguousarray(predicted), compared, self.grid, blur_column, r, w,
                                 bool(pose_fixed), *self._camera_terms, np.asarray(centre, dtype=np.float64),
                                 *self._belt_terms)

    def compared(self, sharp: np.ndarray) -> np.ndarray:
        """The returns this part's prediction is compared with, the model as in `sharp`."""
        return self.valid & (~self.near_others | self.model_pixels(sharp))

    @staticmethod
    def blurred(sharp: np.ndarray, sigma_px: float) -> np.ndarray:
        return ndimage.gaussian_filter(sharp, sigma_px, mode="nearest", truncate=2.0)


@numba.njit(cache=True, nogil=True)
def _normal_equations(P, compared, sampled, blur_column, r, w, pose_fixed, fx, fy, cx, cy, R_bc, t_bc, centre, up,
                      R_cb, shifts):
    """_Scene.normal_equations: cx, cy in window pixels, `sampled` the pixels the pose's columns
    are taken on. The prediction's image gradient as np.gradient's (central differences,
    one-sided at the window's edges); the motion of the surface a pixel sees, from its point
    back-projected at the predicted depth, through the camera's projection."""
    h, wd = P.shape
    H = np.zeros((4, 4))
    g = np.zeros(4)
    J = np.zeros(4)
    row = 0
    deg = math.pi / 180.0
    for v in range(h):
        for u in range(wd):
            if not compared[v, u]:
                continue
            J[0] = J[1] = J[2] = 0.0
            J[3] = blur_column[row]
            if not pose_fixed and sampled[v, u]:
                gu = (P[v, u + 1] - P[v, u - 1]) / 2.0 if 0 < u < wd - 1 else (P[v, 1] - P[v, 0] if u == 0 else P[v, u] - P[v, u - 1])
                gv = (P[v + 1, u] - P[v - 1, u]) / 2.0 if 0 < v < h - 1 else (P[1, u] - P[0, u] if v == 0 else P[v, u] - P[v - 1, u])
                if abs(gu) + abs(gv) > 1e-9:
                    z = P[v, u]
                    x = (u - cx) / fx * z
                    y = (v - cy) / fy * z
                    a0 = R_bc[0, 0] * x + R_bc[0, 1] * y + R_bc[0, 2] * z + t_bc[0] - centre[0]
                    a1 = R_bc[1, 0] * x + R_bc[1, 1] * y + R_bc[1, 2] * z + t_bc[1] - centre[1]
                    a2 = R_bc[2, 0] * x + R_bc[2, 1] * y + R_bc[2, 2] * z + t_bc[2] - centre[2]
                    # up x a per degree, in the camera frame
                    b0 = (up[1] * a2 - up[2] * a1) * deg
                    b1 = (up[2] * a0 - up[0] * a2) * deg
                    b2 = (up[0] * a1 - up[1] * a0) * deg
                    z2 = z * z
                    for k in range(3):  # r = O - P(u - motion)
                        if k < 2:
                            d0, d1, d2 = shifts[k, 0], shifts[k, 1], shifts[k, 2]
                        else:
                            d0 = R_cb[0, 0] * b0 + R_cb[0, 1] * b1 + R_cb[0, 2] * b2
                            d1 = R_cb[1, 0] * b0 + R_cb[1, 1] * b1 + R_cb[1, 2] * b2
                            d2 = R_cb[2, 0] * b0 + R_cb[2, 1] * b1 + R_cb[2, 2] * b2
                        mu = fx * (d0 * z - x * d2) / z2
                        mv = fy * (d1 * z - y * d2) / z2
                        J[k] = gu * mu + gv * mv
            wk = w[row]
            for i in range(4):
                g[i] -= J[i] * wk * r[row]
                for j in range(4):
                    H[i, j] += J[i] * wk * J[j]
            row += 1
    return H, g


def warm_up() -> None:
    """Load the fit's compiled normal equations from numba's cache (the first call in a process)."""
    z = np.zeros((2, 2))
    _normal_equations(np.ones((2, 2)), z > 0, z > 0, np.zeros(0), np.zeros(0), np.zeros(0), False, 1.0, 1.0, 0.0,
                      0.0, np.eye(3), np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 1.0]), np.eye(3), np.zeros((2, 3)))


def _snapped(model: PartModel, T: np.ndarray, plane: Plane) -> np.ndarray:
    """The pose turned onto the rest face nearest to how it lies, and set down on the belt."""
    up = plane.normal / np.linalg.norm(plane.normal)
    facet, _ = nearest_rest_facet(model, -(T[:3, :3].T @ up))
    a = T[:3, :3] @ rest_facet_normals(model)[facet]  # the facet's outward normal: turned to point down
    axis = np.cross(a, -up)
    R = np.eye(3)
    if np.linalg.norm(axis) > 1e-12:  # (the nearest facet is never turned upside down)
        R = rotation_about(axis, float(np.arccos(np.clip(-(a @ up), -1.0, 1.0))))[:3, :3]
    centre = transform_points(T, model.points.mean(axis=0)[None])[0]
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ (T[:3, 3] - centre) + centre
    lowest = float(plane.signed_distance(transform_points(out, model.vertices)).min())
    out[:3, 3] -= lowest * up
    return out


def tall_pixels(model: PartModel, T_base_part: np.ndarray, scene: _Scene) -> int:
    """How many of the model's rendered pixels lie at least TALL_MM above the belt (along the ray)."""
    sharp = scene.unblurred(model, T_base_part)
    return int((((scene.belt - sharp) > TALL_MM) & scene.model_pixels(sharp)).sum())


def _cauchy_weights(r: np.ndarray, scale: float) -> np.ndarray:
    return 1.0 / (1.0 + (r / scale) ** 2)


def _cost(r: np.ndarray, scale: float) -> float:
    return float(np.sum(np.log1p((r / scale) ** 2)))


def fit(
    model: PartModel,
    T_start: np.ndarray,
    scene: _Scene,
    sigma0_px: float,
    pose_fixed: bool = False,
    iterations: int = ITERATIONS,
    resumed: SmearFit | None = None,
) -> SmearFit:
    """Gauss-Newton (Cauchy-weighted, Levenberg damped) on (shift, turn, blur width). The pose's
    derivatives come from the prediction's image gradient and the motion of what each pixel sees
    (one rendering per step, not one per parameter); the blur width's by blurring again.
    pose_fixed: the pose is kept as given (a known pose, judged), only the blur width is fitted.
    resumed: a screened fit carried on (from its pose and blur; its shift counts from its start)."""
    T0 = T_start if pose_fixed else _snapped(model, T_start, scene.plane)
    centre = transform_points(T0, model.points.mean(axis=0)[None])[0]
    origin = centre if resumed is None else resumed.start_centre
    lo, hi = MIN_SIGMA_PX, SIGMA_RANGE * sigma0_px
    p = np.array([0.0, 0.0, 0.0, sigma0_px if resumed is None else resumed.sigma_px])
    scale = CAUCHY_SIGMAS * scene.noise_mm
    sharp = scene.unblurred(model, T0)
    compared = scene.compared(sharp)  # fixed through the fit, so costs compare
    predicted = scene.blurred(sharp, p[3])
    r = (scene.observed - predicted)[compared]
    cost = _cost(r, scale)
    damping = 1e-3
    for _ in range(iterations):
        blur_column = -(scene.blurred(sharp, p[3] + STEP_PX) - predicted)[compared] / STEP_PX
        w = _cauchy_weights(r, scale)
        e1, e2, _ = scene.axes
        H, g = scene.normal_equations(predicted, compared, centre + p[0] * e1 + p[1] * e2, blur_column, r, w,
                                      pose_fixed)
        improved = False
        for attempt in range(4):
            delta = np.linalg.solve(H + damping * np.diag(np.diag(H) + 1e-9), g)
            if attempt and np.all(np.abs(delta) < CONVERGED):
                break  # a step shortened below one that counts: the fit sits at its minimum
            q = p + delta
            q[3] = np.clip(q[3], lo, hi)
            sharp_q = scene.unblurred(model, scene.moved(T0, centre, q))
            predicted_q = scene.blurred(sharp_q, q[3])
            r_q = (scene.observed - predicted_q)[compared]
            cost_q = _cost(r_q, scale)
            if cost_q < cost:
                p, sharp, predicted, r, cost, improved = q, sharp_q, predicted_q, r_q, cost_q, True
                damping = max(damping / 10.0, 1e-6)
                break
            damping = max(damping * 10.0, RETRY_DAMPING)
        if not improved or np.all(np.abs(delta) < CONVERGED):
            break
    T = scene.moved(T0, centre, p)
    scores = _scores(scene, sharp, predicted, p[3])
    e1, e2, up = scene.axes
    moved = centre + p[0] * e1 + p[1] * e2 - origin
    scores["smear_shift_mm"] = float(np.linalg.norm(moved - (moved @ up) * up))
    with np.errstate(invalid="ignore"):
        explained = np.abs(scene.observed - predicted) <= CAUCHY_SIGMAS * scene.noise_mm
    return SmearFit(T, float(p[3]), scores, scene.window, explained, origin)


def _scores(scene: _Scene, sharp: np.ndarray, predicted: np.ndarray, sigma_px: float) -> dict[str, float]:
    """Agreement over the returns above the belt, in the prediction or observed, that the part's
    prediction is compared with (_Scene.compared: where the model lies, another segment's pixels
    count too, or a pose whose body lay on a neighbour's would go unchecked there). Except where
    another segment is seen in front of the prediction: the neighbour hides the part there (off
    the optical axis a bracket's 50 mm strip stands in front of the next one's), which says
    nothing against the pose; seen behind it, the pose claims material the camera saw through."""
    tol = CAUCHY_SIGMAS * scene.noise_mm
    with np.errstate(invalid="ignore"):
        above = ((scene.belt - predicted) > tol) | _seen_above(scene.belt - scene.observed, tol)
        hidden = scene.near_others & (scene.observed < predicted - tol)
    judged = above & scene.compared(sharp) & ~hidden
    r = (scene.observed - predicted)[judged]
    inl = np.abs(r) <= tol
    n = len(r)
    return {
        "smear_pixels": float(n),
        "smear_inlier_ratio": float(inl.mean()) if n else 0.0,
        "smear_see_through": float((r > tol).mean()) if n else 1.0,
        "smear_rmse_mm": float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float("inf"),
        "smear_sigma_px": float(sigma_px),
    }


def _seen_above(height: np.ndarray, tol: float) -> np.ndarray:
    """Where the observation stands above the belt by more than tol, taken on the median of the
    3 x 3 pixels around (SEEN_ABOVE_MEDIAN_PX): a surface, not a flying pixel or a noise tail,
    which a return picked for its own height would be (an outlier to any pose that predicts belt
    there). No return counts as belt."""
    above = np.nan_to_num(height, nan=0.0) > tol
    k = SEEN_ABOVE_MEDIAN_PX
    if k <= 1:
        return above
    # the median of k x k heights (k odd) lies above tol exactly where most of them do: a count
    # of the pixels above, a twelfth of the time of the median filter's sort (called for every fit)
    count = ndimage.correlate(above.astype(np.uint8), np.ones((k, k), dtype=np.uint8), mode="nearest")
    return count > (k * k) // 2


def judge(scores: dict[str, float], noise_mm: float) -> list[str]:
    """What fails (empty: accepted)."""
    failures = []
    if scores["smear_pixels"] < MIN_COMPARED_PIXELS:
        failures.append(f"only {scores['smear_pixels']:.0f} returns compared < {MIN_COMPARED_PIXELS}")
    if scores["smear_inlier_ratio"] < MIN_INLIER_RATIO:
        failures.append(f"smeared inlier ratio {scores['smear_inlier_ratio']:.3f} < {MIN_INLIER_RATIO:.2f}")
    if scores["smear_see_through"] > MAX_SEE_THROUGH:
        failures.append(f"smeared see-through {scores['smear_see_through']:.3f} > {MAX_SEE_THROUGH:.2f}")
    if scores["smear_rmse_mm"] > MAX_RMSE_SIGMAS * noise_mm:
        failures.append(f"smeared rmse {scores['smear_rmse_mm']:.2f} mm > {MAX_RMSE_SIGMAS * noise_mm:.2f} mm")
    if scores.get("fitness", 1.0) < MIN_FITNESS:
        failures.append(f"smeared fitness {scores['fitness']:.2f} < {MIN_FITNESS:.2f}")  # its segment explained
    if scores.get("truncation", 0.0) > MAX_TRUNCATION:
        failures.append(f"truncated at the image border {scores['truncation']:.2f} > {MAX_TRUNCATION:.2f}")
    if scores["smear_shift_mm"] > MAX_SHIFT_MM:
        failures.append(f"moved {scores['smear_shift_mm']:.1f} mm from its start > {MAX_SHIFT_MM:.0f} mm")
    return failures


def window_for(model: PartModel, T: np.ndarray, camera: Camera, T_base_camera: np.ndarray,
               sigma0_px: float) -> Window | None:
    """The window (clipped to the image) covering the model at T, grown by the blur's reach and
    room to move; None if too little of it is in the image."""
    margin = int(np.ceil(WINDOW_MARGIN_SIGMAS * SIGMA_RANGE * sigma0_px)) + WINDOW_MARGIN_PX
    rendered = render_window(model, invert(T_base_camera) @ T, camera, margin_px=margin)
    if rendered is None:
        return None
    ru0, rv0, (h, w) = rendered
    u0, v0 = max(ru0, 0), max(rv0, 0)
    u1, v1 = min(ru0 + w, camera.width), min(rv0 + h, camera.height)
    if u1 - u0 < 8 or v1 - v0 < 8:
        return None
    return Window(u0, v0, u1, v1)


@dataclass(frozen=True, eq=False)
class Outcome:
    model: PartModel
    T_base_part: np.ndarray
    verdict: Verdict


@dataclass(frozen=True, eq=False)
class Frame:
    """What the path needs of one frame: its depth (H, W, mm, NaN = no return), the camera, the
    belt (base frame), and the noise and edge band the frame itself shows (detect.SensorNoise)."""

    depth: np.ndarray
    camera: Camera
    T_base_camera: np.ndarray
    plane: Plane
    noise_mm: float
    edge_band_px: int


def match(
    starts: list[tuple[PartModel, np.ndarray]],
    frame: Frame,
    blocked: np.ndarray | None = None,
    segment_pixels: np.ndarray | None = None,
) -> Outcome | None:
    """The best smeared fit over the starting poses (the normal path's best first), judged; None
    without starts. A fit that passes is still rejected if another distinct pose, or a
    near-symmetric twin of it, passes the inlier ratio within AMBIGUITY_MARGIN.

    The verdict's scores carry verify's names too, so a smeared detection ranks with the others
    (verify.quality): inlier_ratio and free_space_violation are the smeared ones, fitness the
    share of segment_pixels (flat image indices) the prediction explains, truncation the share of
    the model outside the image."""
    sigma0 = first_sigma_px(frame.edge_band_px)
    fits: list[tuple[PartModel, SmearFit]] = []
    scene_of: dict[int, _Scene] = {}  # the window each fit was made in, by id
    twinned: set[int] = set()  # the fits whose twins were fitted
    for model, T in _distinct(starts, frame.plane)[:STARTS]:
        scene = _scene_for(model, T, frame, sigma0, blocked)
        if scene is None:
            continue
        if not fits:
            f = fit(model, T, scene, sigma0)
        else:
            # a later start only matters if it could rival the best: screened first
            f = fit(model, T, scene, sigma0, iterations=SCREEN_ITERATIONS)
            best = max(g.scores["smear_inlier_ratio"] for _, g in fits)
            if f.scores["smear_inlier_ratio"] >= best - SCREEN_GAP:
                f = fit(model, f.T_base_part, scene, sigma0, resumed=f)
        twins = _twins(model, f, scene, sigma0)
        twinned.add(id(f))
        scene_of.update({id(g): scene for _, g in [(model, f), *twins]})
        fits += [(model, f), *twins]
    return _judged(_with_the_best_s_twins(fits, twinned, scene_of, sigma0), frame, segment_pixels, blocked)


# a best fit that is a twin gets its own twins fitted; one of those may be the best then, and so on
BEST_TWIN_ROUNDS = 3


def _with_the_best_s_twins(fits, twinned: set[int], scene_of: dict[int, _Scene], sigma0: float):
    """The fits, and the best one's own twins where it is a twin itself (the turn back from one):
    a pose is accepted only against its own twins. A stepped block on time of flight (single
    scene 131) was accepted 180 deg off as the turn back from a poor start's twin (0.967 of the
    returns explained); its own half turn, the truth, explains them as well. Again while the best
    is one of the twins just added (BEST_TWIN_ROUNDS at most): in scene 181 the turn back of the
    best's twin (0.970 explained, 180 deg off) became the best, and its own half turn had not been
    fitted."""
    if not fits:
        return fits
    for _ in range(BEST_TWIN_ROUNDS):
        model, best = max(fits, key=lambda mf: mf[1].scores["smear_inlier_ratio"])
        if id(best) in twinned:
            return fits
        scene = scene_of[id(best)]
        twins = _twins(model, best, scene, sigma0)
        twinned.add(id(best))
        scene_of.update({id(g): scene for _, g in twins})
        fits = [*fits, *twins]
    return fits


def known_pose(
    model: PartModel,
    T_base_part: np.ndarray,
    frame: Frame,
    blocked: np.ndarray | None = None,
    segment_pixels: np.ndarray | None = None,
) -> Verdict | None:
    """Would this pose (a ground truth) pass here as it is? Only the blur width is fitted; its
    near-symmetric twins are fitted in full. None where the path does not judge the part."""
    sigma0 = first_sigma_px(frame.edge_band_px)
    scene = _scene_for(model, T_base_part, frame, sigma0, blocked)
    if scene is None:
        return None
    f = fit(model, T_base_part, scene, sigma0, pose_fixed=True)
    # the known pose stays first: a twin must beat it to be chosen, as in match
    outcome = _judged([(model, f), *_twins(model, f, scene, sigma0)], frame, segment_pixels, blocked)
    return None if outcome is None else outcome.verdict


def polish(
    model: PartModel,
    T_base_part: np.ndarray,
    frame: Frame,
    blocked: np.ndarray | None = None,
) -> SmearFit | None:
    """A pose the normal path accepted, fitted once more through the smear (shift across the belt,
    turn about its normal, blur width; height and tilt from the face it lies on). None where this
    path does not judge the part (too little of it tall, or out of the image).

    The normal fit takes the outline where the smear crosses half the step, which is right for a
    clean step from the belt. In time-of-flight clutter its biggest errors came from the low steps
    beside tall ones (a bracket's 5 mm base next to its 40 mm flange: the base's outline frays by
    the noise over a few millimetres and turns the fit about the flange). Measured on the 14
    brackets of bench seeds 0 and 2 whose normal fit was 0.6-0.86 deg or 0.8-0.92 mm off, the
    polish brought them to 0.04-0.27 deg and 0.04-0.54 mm: the prediction through the blur uses
    every return the step smears, the outline only the crossing."""
    sigma0 = first_sigma_px(frame.edge_band_px)
    scene = _scene_for(model, T_base_part, frame, sigma0, blocked)
    if scene is None:
        return None
    return fit(model, T_base_part, scene, sigma0)


def _scene_for(model: PartModel, T: np.ndarray, frame: Frame, sigma0: float, blocked) -> _Scene | None:
    """The window around the model at T, or None if the part is not one this path can judge."""
    window = window_for(model, T, frame.camera, frame.T_base_camera, sigma0)
    if window is None:
        return None
    scene = _Scene(frame.depth, frame.camera, frame.T_base_camera, frame.plane, window, blocked, frame.noise_mm,
                   int(np.ceil(BLUR_REACH_SIGMAS * sigma0)))
    return scene if tall_pixels(model, T, scene) >= MIN_TALL_PIXELS else None


def _twins(model: PartModel, f: SmearFit, scene: _Scene, sigma0: float) -> list[tuple[PartModel, SmearFit]]:
    """The fit's near-symmetric twins and, where the camera sees it alike, its half turn on the belt
    (verify.seen_alike_half_turn), each fitted in full: a twin that explains the returns as well
    makes the fit ambiguous (_judged)."""
    twins = [(model, fit(model, f.T_base_part @ S, scene, sigma0)) for S in near_symmetries(model)]
    turned = seen_alike_half_turn(model, f.T_base_part, scene.plane, scene.camera, scene.T_base_camera,
                                  CAUCHY_SIGMAS * scene.noise_mm)
    if turned is not None:
        # judged where it lies too (only the blur fitted), as detect's half turn is: a refit from it
        # can run away where the turned pose, as it lies, explains the returns as well;
        twin = _fitted_both_ways(model, turned, scene, sigma0)
        # and the turn back from the twin's own fit: a poor fit of the part (0.70 of the returns
        # explained) had its half turn fitted well (0.98), and the part itself, half turned from
        # there, explained the returns as well
        # (through the pivot the camera sees alike from there, as the twin was turned)
        back_start = seen_alike_half_turn(model, twin.T_base_part, scene.plane, scene.camera, scene.T_base_camera,
                                          CAUCHY_SIGMAS * scene.noise_mm)
        if back_start is None:
            back_start = half_turned_on_belt(model, twin.T_base_part, scene.plane)
        back = _fitted_both_ways(model, back_start, scene, sigma0)
        twins += [(model, twin), (model, back)]
    return twins


def _fitted_both_ways(model: PartModel, T: np.ndarray, scene: _Scene, sigma0: float) -> SmearFit:
    """The better of the fit from T and of T as it lies (only the blur fitted)."""
    fits = (fit(model, T, scene, sigma0), fit(model, T, scene, sigma0, pose_fixed=True))
    return max(fits, key=lambda g: g.scores["smear_inlier_ratio"])


def _judged(fits, frame: Frame, segment_pixels, blocked=None) -> Outcome | None:
    """The likeliest fit judged (_likeliest); another distinct pose within AMBIGUITY_MARGIN of its
    inlier ratio makes it ambiguous, unless the returns where the two predictions differ
    decisively favour it (evidence)."""
    if not fits:
        return None
    ranked = sorted(fits, key=lambda mf: -mf[1].scores["smear_inlier_ratio"])  # stable: ties keep order
    favours = _Likelihoods(frame, blocked).favours
    model, best = _likeliest(ranked, favours)
    rendering = render_model(model, invert(frame.T_base_camera) @ best.T_base_part, frame.camera)
    scores = dict(best.scores)
    scores.update(_verify_names(scores, best, segment_pixels, rendering, frame.camera))
    failures = judge(scores, frame.noise_mm)
    if not failures:
        rival = next((f for m, f in _contenders(model, best, ranked) if not favours(model, best, m, f)), None)
        if rival is not None:
            failures.append(f"{AMBIGUOUS}: another pose explains the smeared returns as well "
                            f"({rival.scores['smear_inlier_ratio']:.3f} vs {best.scores['smear_inlier_ratio']:.3f})")
    reason = "; ".join(failures) if failures else "ok"
    return Outcome(model, best.T_base_part, Verdict(not failures, reason, scores, rendering))


# The inlier ratio counts returns within 3 sigma, and poses can differ mostly inside that: on
# time-of-flight clutter (seed 0) a Z bracket lying flat explained 0.989 of the returns and its
# half turn 0.983-0.987 (scenes 8 and 46), and in scene 35 a pose 20 mm off, on a segment that
# held a neighbour's piece too, explained 0.992 and the true pose 0.990. Over the 6000-8000
# pixels where the two predictions differ, the likelihood ratio favoured the truth by 2000-8500
# nats (0.3-1.1 a pixel; decisive is DECISIVE_NATS and DECISIVE_NATS_PER_PIXEL).
LIKELIEST_ROUNDS = 3  # a fit the returns favour over the best may itself be beaten by another


def _likeliest(ranked, favours):
    """The best fit by inlier ratio, or a distinct fit within AMBIGUITY_MARGIN of it that the
    returns decisively favour over it (favours), and so on."""
    model, best = ranked[0]
    for _ in range(LIKELIEST_ROUNDS):
        better = next(((m, f) for m, f in _contenders(model, best, ranked) if favours(m, f, model, best)), None)
        if better is None:
            break
        model, best = better
    return model, best


def _contenders(model: PartModel, best: SmearFit, ranked):
    """The fits other than `best` whose inlier ratio comes within AMBIGUITY_MARGIN of its (or
    above), and that are another pose (another model, or this one farther than SAME_POSE)."""
    floor = best.scores["smear_inlier_ratio"] - AMBIGUITY_MARGIN
    return [(m, f) for m, f in ranked if f is not best and f.scores["smear_inlier_ratio"] >= floor
            and not (m is model and same_pose(f.T_base_part, best.T_base_part, model.symmetry_group,
                                              SAME_POSE_MM, SAME_POSE_DEG))]


class _Likelihoods:
    """Which of two fits the returns decisively favour (evidence), each pair compared once: the
    ratio is antisymmetric, and the choice of the likeliest and the ambiguity check ask both ways."""

    def __init__(self, frame: Frame, blocked):
        self.frame, self.blocked = frame, blocked
        self._told: dict[tuple[int, int], Evidence] = {}

    def favours(self, model_a: PartModel, a: SmearFit, model_b: PartModel, b: SmearFit) -> bool:
        """Do the returns decisively favour fit a over fit b? (Only poses of one model compare.)"""
        if model_a is not model_b:
            return False
        if (id(a), id(b)) not in self._told:
            told = evidence(model_a, a.T_base_part, b.T_base_part, self.frame, self.blocked)
            self._told[id(a), id(b)] = told
            self._told[id(b), id(a)] = Evidence(-told.nats, told.pixels)
        told = self._told[id(a), id(b)]
        return told.decisive and told.nats > 0


def _verify_names(scores, best: SmearFit, segment_pixels, rendering, camera) -> dict[str, float]:
    hit = np.isfinite(rendering.depth)
    vv, uu = np.nonzero(hit)
    vv, uu = vv + rendering.v0, uu + rendering.u0
    inside = (uu >= 0) & (uu < camera.width) & (vv >= 0) & (vv < camera.height)
    fitness = 1.0
    if segment_pixels is not None and len(segment_pixels):
        v, u = np.divmod(np.asarray(segment_pixels), camera.width)
        w = best.window
        inside_window = (u >= w.u0) & (u < w.u1) & (v >= w.v0) & (v < w.v1)
        ok = np.zeros(len(v), dtype=bool)
        ok[inside_window] = best.explained[v[inside_window] - w.v0, u[inside_window] - w.u0]
        fitness = float(ok.mean())
    return {
        "inlier_ratio": scores["smear_inlier_ratio"],
        "free_space_violation": scores["smear_see_through"],
        "fitness": fitness,
        "truncation": 1.0 - float(inside.mean()) if len(inside) else 1.0,
    }


def _distinct(starts: list[tuple[PartModel, np.ndarray]], plane: Plane) -> list[tuple[PartModel, np.ndarray]]:
    """The starts set down on their faces, in order, without repeats."""
    out: list[tuple[PartModel, np.ndarray]] = []
    for model, T in starts:
        Ts = _snapped(model, T, plane)
        if not any(m is model and same_pose(Ts, U, model.symmetry_group, SAME_START_MM, SAME_START_DEG)
                   for m, U in out):
            out.append((model, Ts))
    return out


# Telling a pose from a twin that verifies about as well (detect._disambiguate). The verification
# scores count inliers over the whole part, and a chamfered corner is a few percent of it: on time
# of flight a chamfered plate and a turned twin scored within 0.01 of each other in half of 40
# single scenes, which were rejected as ambiguous. Where the two predictions differ the returns
# still say which is there: the log-likelihood ratio over those pixels, each through the smear.
# Measured on those scenes (and 30 each of stereo and structured light, seed 0), the pose nearer
# the truth was ahead by 194-284 nats on time of flight (0.21-0.45 a differing pixel), ~1070 on
# stereo and ~2100 on structured light; where neither pose was the truth, |ratio| <= 26 nats
# (<= 0.03 a pixel). A decision needs both margins:
DECISIVE_NATS = 75.0
DECISIVE_NATS_PER_PIXEL = 0.12
DIFFERS_SIGMAS = 0.2  # predictions closer than this (in noise sigmas) do not tell the poses apart


@dataclass(frozen=True)
class Evidence:
    """How much better pose a explains the returns than pose b: the log-likelihood ratio (nats,
    positive for a) over the `pixels` where their predictions differ."""

    nats: float
    pixels: int

    @property
    def decisive(self) -> bool:
        return abs(self.nats) >= max(DECISIVE_NATS, DECISIVE_NATS_PER_PIXEL * self.pixels)


def _neg_log_likelihood(r: np.ndarray, noise_mm: float) -> np.ndarray:
    """Per return, up to a constant: Gaussian near zero (r^2 / 2 sigma^2), a Student-t tail so
    that a flying pixel or a dropout's neighbour costs a few nats, not hundreds."""
    return np.log1p(0.5 * (r / noise_mm) ** 2)


def evidence(model: PartModel, T_a: np.ndarray, T_b: np.ndarray, frame: Frame,
             blocked: np.ndarray | None = None, sigma_px: float | None = None) -> Evidence:
    """Which of two poses of one model the returns favour, each predicted as this path predicts
    a part (over the belt, blurred by the frame's first smear width, or by sigma_px), compared on
    the pixels where the two predictions differ. Works on any sensor: a sharp one's blur is a
    pixel."""
    sigma0 = first_sigma_px(frame.edge_band_px)
    windows = [window_for(model, T, frame.camera, frame.T_base_camera, sigma0) for T in (T_a, T_b)]
    if None in windows:
        return Evidence(0.0, 0)
    a, b = windows
    window = Window(min(a.u0, b.u0), min(a.v0, b.v0), max(a.u1, b.u1), max(a.v1, b.v1))
    scene = _Scene(frame.depth, frame.camera, frame.T_base_camera, frame.plane, window, blocked, frame.noise_mm,
                   int(np.ceil(BLUR_REACH_SIGMAS * sigma0)))
    sharp_a, sharp_b = scene.unblurred(model, T_a), scene.unblurred(model, T_b)
    blur = sigma0 if sigma_px is None else sigma_px
    pred_a, pred_b = scene.blurred(sharp_a, blur), scene.blurred(sharp_b, blur)
    telling = ((scene.compared(sharp_a) | scene.compared(sharp_b))
               & (np.abs(pred_a - pred_b) > DIFFERS_SIGMAS * frame.noise_mm))
    observed = scene.observed[telling]
    nats = np.sum(_neg_log_likelihood(observed - pred_b[telling], frame.noise_mm)
                  - _neg_log_likelihood(observed - pred_a[telling], frame.noise_mm))
    return Evidence(float(nats), int(telling.sum()))
