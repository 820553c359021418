"""The 52 ARKit blendshapes of the default head, as smooth displacement fields evaluated at its vertices.

Each shape is ``weight field × motion``: rotations about hinges (jaw about the temporomandibular axis, lids about
the eye centre, lips about their roots, eyeballs about their centres) or translations, with smooth falloff
weights, so any linear combination stays continuous (no tearing). Conventions follow ARKit: ``Left`` is the
avatar's own left (+X), ``mouthClose`` closes the lips *on top of* ``jawOpen`` (alone it pushes them together),
and the neutral pose has the lips touching and the eyes open.
"""

from __future__ import annotations

import numpy as np

from .arkit import ARKIT_BLENDSHAPES
from .head import DEG, HeadGeometry, HeadRig, eye_angles, head_landmarks, part_distances, smoothstep


def _rot_x(d: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotate offsets about +X; positive angles move points in front (+Z) downward."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([d[:, 0], d[:, 1] * c - d[:, 2] * s, d[:, 1] * s + d[:, 2] * c], axis=1)


def _rot_y(d: np.ndarray, angle: float) -> np.ndarray:
    """Rotate offsets about +Y; positive angles move points in front (+Z) toward +X."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([d[:, 0] * c + d[:, 2] * s, d[:, 1], -d[:, 0] * s + d[:, 2] * c], axis=1)


def _gauss(v: np.ndarray, center: tuple[float, float, float], radii: tuple[float, float, float]) -> np.ndarray:
    q = (v - np.asarray(center)) / np.asarray(radii)
    return np.exp(-(q * q).sum(1))


class _Fields:
    """Weight fields shared by several shapes, computed once per rig."""

    def __init__(self, rig: HeadRig) -> None:
        g: HeadGeometry = rig.geometry
        self.g = g
        self.v = rig.vertices
        self.n = rig.normals
        self.skin = (rig.part == 0).astype(np.float64)
        self.part = rig.part
        pre = rig.pre_zip
        x, y, z = pre[:, 0], pre[:, 1], pre[:, 2]
        self.x, self.y, self.z = x, y, z
        e = y - g.mouth_y
        self.e = e
        foot = g.slit_footprint(pre)
        # upper vs lower lip: sharp inside the slit (the lips are separate surfaces), gradual beyond the corners
        band = 0.0009 + 0.008 * smoothstep(0.0, 0.006, foot)
        self.upper = smoothstep(-band, band, e) * self.skin
        self.lower = (1.0 - smoothstep(-band, band, e)) * self.skin
        dist = part_distances(pre, g)
        near_upper_teeth = 1.0 - smoothstep(0.0005, 0.002, dist["teeth_upper"])
        near_lower_teeth = 1.0 - smoothstep(0.0005, 0.002, dist["teeth_lower"])
        near_tongue = 1.0 - smoothstep(0.0005, 0.003, dist["tongue"])
        soft = (1.0 - near_upper_teeth) * (1.0 - near_lower_teeth) * (1.0 - near_tongue)  # lips, not teeth
        hw = g.mouth_half_width
        lat = 1.0 - smoothstep(hw - 0.002, hw + 0.012, np.abs(x))
        lat = lat * soft
        front = smoothstep(0.066, 0.082, z)
        self.lip_u = self.upper * lat * front * (1.0 - smoothstep(0.006, 0.02, e))
        self.lip_l = self.lower * lat * front * (1.0 - smoothstep(0.007, 0.022, -e))
        self.lips = self.lip_u + self.lip_l
        self.lip_u_tight = self.upper * lat * front * (1.0 - smoothstep(0.004, 0.011, e))
        self.lip_l_tight = self.lower * lat * front * (1.0 - smoothstep(0.005, 0.013, -e))
        self.mouth = _gauss(pre, (0.0, g.mouth_y, 0.09), (0.032, 0.024, 0.05)) * self.skin * soft
        # jaw: everything below the line from the mouth back to the hinge, in front of the ear, above the neck
        hinge = np.asarray(g.hinge)
        t = np.clip((0.075 - z) / 0.08, 0.0, 1.0)
        y_sep = g.mouth_y + (hinge[1] - g.mouth_y) * t
        jband = 0.0009 + 0.014 * smoothstep(0.0, 0.015, foot)
        below = 1.0 - smoothstep(-jband, jband, y - y_sep)
        behind = smoothstep(hinge[2] - 0.012, hinge[2] + 0.022, z)
        y_mand = -0.118 + (0.118 - 0.085) * np.clip((0.07 - z) / 0.075, 0.0, 1.0)
        neck = smoothstep(y_mand - 0.035, y_mand - 0.003, y)
        # the teeth are rigid: the upper row stays with the skull, the lower row goes with the jaw
        below = below * (1.0 - near_upper_teeth) + (1.0 - below) * near_lower_teeth
        self.jaw = below * behind * neck * self.skin
        self.hinge = hinge
        d = self.v - hinge
        rotated = _rot_x(d, g.jaw_open_angle) + hinge
        self.jaw_motion = rotated - self.v + np.array([0.0, -0.001, 0.003])  # small forward glide of the condyle
        self.tongue = (1.0 - smoothstep(0.0005, 0.004, dist["tongue"])) * smoothstep(0.025, 0.07, z) * self.skin
        self.inner = (np.abs(dist["cavity"]) < 0.0015) & (foot < 0.0) & (z < 0.083)
        # lid closure is calibrated on the meshed margins: the fraction of the nominal fissure that the
        # upper and lower lid landmarks actually span, per eye
        marks = head_landmarks(rig)
        self.lid_scale = {}
        for side, tag in ((1, "l"), (-1, "r")):
            c = g.eye_center(side)
            _, th_u, ph_u = eye_angles(self.v[[marks[f"upper_lid_{tag}"]]], c, side)
            _, th_l, ph_l = eye_angles(self.v[[marks[f"lower_lid_{tag}"]]], c, side)
            nominal = 0.78 * self.gap(th_u)[0] + 0.22 * self.gap(th_l)[0]
            self.lid_scale[side] = float((ph_u[0] - ph_l[0]) / nominal)

    def corner(self, side: int, radius: float) -> np.ndarray:
        g = self.g
        cx = side * (g.mouth_half_width - 0.0015)
        c = (cx, g.mouth_y, float(g.lip_arc_z(np.array([cx]))[0]))
        return _gauss(self.v, c, (radius, radius, radius)) * self.skin

    def side(self, side: int, width: float = 0.006) -> np.ndarray:
        return smoothstep(-width, width, side * self.x)

    def lid(self, side: int, upper: float, lower: float, upper_abs: float = 0.0, lower_abs: float = 0.0) -> np.ndarray:
        """Upper lid rotated down by ``upper`` × the fissure's height (+ ``upper_abs`` radians), lower lid up by
        ``lower`` × the height (+ ``lower_abs``); the height varies along the lid, so corners stay put."""
        g = self.g
        c = g.eye_center(side)
        r, theta, phi = eye_angles(self.v, c, side)
        up_m, lo_m = g.fissure_margins(theta)
        mid = 0.5 * (up_m + lo_m)
        split = smoothstep(mid - 3 * DEG, mid + 3 * DEG, phi)
        w_up = split * (1.0 - smoothstep(up_m + 14 * DEG, up_m + 42 * DEG, phi))
        w_lo = (1.0 - split) * (1.0 - smoothstep(-lo_m + 10 * DEG, -lo_m + 34 * DEG, -phi))
        radial = 1.0 - smoothstep(g.eye_radius + 0.006, g.eye_radius + 0.014, r)
        front = smoothstep(-0.008, 0.0, self.v[:, 2] - c[2])
        corners = 1.0 - smoothstep(g.fissure_half_width, g.fissure_half_width + 22 * DEG, np.abs(theta))
        w = radial * front * corners * self.skin
        d = self.v - c
        height = self.gap(theta, side)
        out = (w * w_up)[:, None] * (_rot_x(d, upper * height + upper_abs) - d)
        out += (w * w_lo)[:, None] * (_rot_x(d, -(lower * height + lower_abs)) - d)
        return out

    def gap(self, theta: np.ndarray, side: int | None = None) -> np.ndarray:
        """Angular height of the fissure at azimuth ``theta`` (calibrated per eye when ``side`` is given)."""
        up_m, lo_m = self.g.fissure_margins(theta)
        return (up_m - lo_m) * (1.0 if side is None else self.lid_scale[side])

    def eyeball(self, side: int, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
        """Rotate one eyeball: positive pitch looks up, positive yaw looks toward +X."""
        code = 1 if side > 0 else 2
        m = self.part == code
        c = self.g.eye_center(side)
        d = self.v[m] - c
        out = np.zeros_like(self.v)
        out[m] = _rot_y(_rot_x(d, -pitch), yaw) - d
        return out


def _mouth_shapes(f: _Fields) -> dict[str, np.ndarray]:
    x, e = f.x, f.e
    hw = f.g.mouth_half_width
    zero = np.zeros_like(f.v)
    s: dict[str, np.ndarray] = {}

    def vec(dx=0.0, dy=0.0, dz=0.0) -> np.ndarray:
        out = zero.copy()
        out[:, 0], out[:, 1], out[:, 2] = dx, dy, dz
        return out

    # a wide-open jaw stretches the upper lip up a little, baring the incisor edges
    s["jawOpen"] = f.jaw[:, None] * f.jaw_motion + vec(dy=0.0018 * f.lip_u_tight)
    s["jawForward"] = vec(dz=0.006 * f.jaw)
    # the jaw swings sideways about a vertical axis through the opposite condyle
    for name, side in (("jawLeft", 1), ("jawRight", -1)):
        pivot = np.array([-side * 0.06, f.hinge[1], f.hinge[2]])
        d = f.v - pivot
        swing = 0.007 / np.hypot(0.06, 0.09 - f.hinge[2])  # ~7 mm at the chin
        s[name] = f.jaw[:, None] * (_rot_y(d, side * swing) - d)
    # lips close over an open jaw: the lower lip takes back 70 % of the jaw motion, the upper lip comes down 30 %
    a = 0.7
    s["mouthClose"] = (
        (-a * f.lip_l * f.jaw)[:, None] * f.jaw_motion
        + ((1 - a) * f.lip_u)[:, None] * f.jaw_motion
        + vec(dy=-0.0018 * f.lip_u_tight)  # undo jawOpen's upper-lip stretch
    )
    round_ = 1.0 - np.clip(x / hw, -1, 1) ** 2
    evert = np.exp(-((e / 0.003) ** 2))
    s["mouthFunnel"] = vec(
        dx=-0.25 * x * f.lips,
        dy=(0.0045 * f.lip_u_tight - 0.0055 * f.lip_l_tight) * round_,
        dz=(0.007 * (1 - 0.3 * (x / hw) ** 2) + 0.003 * evert) * f.lips,
    )
    s["mouthPucker"] = vec(
        dx=-0.4 * x * f.lips, dy=-0.3 * e * f.lips, dz=0.011 * (1 - 0.5 * np.clip(x / hw, -1, 1) ** 2) * f.lips
    )
    for name, side in (("Left", 1), ("Right", -1)):
        sd = f.side(side)
        press = f.lips * sd
        s[f"mouthPress{name}"] = vec(dx=side * 0.002 * press, dy=-0.45 * e * press, dz=-0.0015 * press)
        bump = np.exp(-(((x - side * 0.011) / 0.012) ** 2)) * sd
        s[f"mouthUpperUp{name}"] = vec(dy=0.0055 * f.lip_u * bump, dz=0.001 * f.lip_u * bump)
        s[f"mouthLowerDown{name}"] = vec(dy=-0.0065 * f.lip_l * bump, dz=0.001 * f.lip_l * bump)
        c16 = f.corner(side, 0.016)
        low = f.lower * _gauss(f.v, (side * 0.03, f.g.mouth_y - 0.02, 0.07), (0.022, 0.025, 0.04))
        s[f"mouthStretch{name}"] = vec(
            dx=side * 0.007 * c16 + side * 0.002 * low, dy=-0.003 * c16 - 0.002 * low, dz=-0.003 * c16
        )
        c17 = f.corner(side, 0.017)
        cheek = _gauss(f.v, (side * 0.037, -0.038, 0.075), (0.016, 0.016, 0.03)) * f.skin
        s[f"mouthSmile{name}"] = vec(
            dx=side * 0.006 * c17, dy=0.0065 * c17 + 0.0028 * cheek, dz=-0.0035 * c17 + 0.0022 * cheek
        )
        c15 = f.corner(side, 0.015)
        s[f"mouthFrown{name}"] = vec(dx=side * 0.0015 * c15, dy=-0.0055 * c15, dz=-0.001 * c15)
        c14 = f.corner(side, 0.014)
        cx = side * (hw + 0.007)
        pit = _gauss(f.v, (cx, f.g.mouth_y, float(f.g.lip_arc_z(np.array([cx]))[0]) - 0.004), (0.005, 0.006, 0.01))
        dimple = vec(dx=side * 0.004 * c14, dy=0.001 * c14, dz=-0.004 * c14) - (0.0018 * pit * f.skin)[:, None] * f.n
        s[f"mouthDimple{name}"] = dimple
    # the mouth slides along the dental arch; the leading side bunches up, so it moves less than the trailing one
    lead = np.clip(x / hw, -1.5, 1.5)
    arch = -0.25 * x * f.mouth
    s["mouthLeft"] = vec(dx=0.008 * f.mouth * (1 - 0.3 * lead), dz=0.008 * arch / hw * np.abs(lead))
    s["mouthRight"] = vec(dx=-0.008 * f.mouth * (1 + 0.3 * lead), dz=-0.008 * arch / hw * np.abs(lead))
    for name, sign, pivot_dy, pivot_dz, tight in (
        ("mouthRollUpper", 1, 0.0045, -0.0055, f.upper * (1.0 - smoothstep(0.007, 0.016, e))),
        ("mouthRollLower", -1, -0.0055, -0.0065, f.lower * (1.0 - smoothstep(0.008, 0.018, -e))),
    ):
        w = tight * (1.0 - smoothstep(hw - 0.002, hw + 0.01, np.abs(x))) * smoothstep(0.066, 0.082, f.z)
        pivot = np.stack([f.v[:, 0], np.full(len(x), f.g.mouth_y + pivot_dy), f.g.lip_arc_z(f.v[:, 0]) + pivot_dz], 1)
        d = f.v - pivot
        s[name] = w[:, None] * (_rot_x(d, sign * 55 * DEG) - d)
    chin = _gauss(f.v, (0.0, f.g.mouth_y - 0.02, 0.085), (0.022, 0.016, 0.03)) * f.lower
    lower_region = np.maximum(f.lip_l, chin)
    broad_u = f.upper * _gauss(f.v, (0.0, f.g.mouth_y, 0.095), (0.03, 0.016, 0.04))
    s["mouthShrugLower"] = vec(dy=0.0042 * lower_region + 0.0025 * f.lip_u, dz=0.003 * lower_region)
    s["mouthShrugUpper"] = vec(dy=0.003 * broad_u + 0.0022 * f.lip_l, dz=0.0022 * broad_u)
    puff = np.zeros(len(x))
    for side in (1, -1):
        puff += _gauss(f.v, (side * 0.036, f.g.mouth_y + 0.01, 0.07), (0.018, 0.02, 0.025))
    puff *= f.skin * (1.0 - f.inner) * (1.0 - 0.7 * f.lips / np.maximum(f.lips.max(), 1e-9))
    s["cheekPuff"] = (0.008 * puff)[:, None] * f.n + vec(dz=0.0015 * f.lips)
    # tongue: glides forward, rises over the lower teeth and flattens; the lips part a little to let it through
    tc = f.g.mouth_y - 0.012
    s["tongueOut"] = vec(
        dy=f.tongue * (0.009 - 0.5 * (f.v[:, 1] - tc)) - 0.003 * f.lip_l_tight + 0.001 * f.lip_u_tight,
        dz=0.038 * f.tongue,
    )
    return s


def _upper_shapes(f: _Fields) -> dict[str, np.ndarray]:
    s: dict[str, np.ndarray] = {}
    zero = np.zeros_like(f.v)

    def vec(dx=0.0, dy=0.0, dz=0.0) -> np.ndarray:
        out = zero.copy()
        out[:, 0], out[:, 1], out[:, 2] = dx, dy, dz
        return out

    above = smoothstep(-0.004, 0.014, f.v[:, 1]) * f.skin  # brows pull the forehead, not the lids
    inner = _gauss(f.v, (0.013, 0.023, 0.09), (0.014, 0.02, 0.04)) + _gauss(
        f.v, (-0.013, 0.023, 0.09), (0.014, 0.02, 0.04)
    )
    s["browInnerUp"] = vec(dy=0.006 * inner * above, dz=0.0006 * inner * above)
    for name, side in (("Left", 1), ("Right", -1)):
        outer = _gauss(f.v, (side * 0.042, 0.02, 0.075), (0.014, 0.018, 0.04)) * above
        s[f"browOuterUp{name}"] = vec(dy=0.006 * outer)
        down = _gauss(f.v, (side * 0.026, 0.022, 0.085), (0.02, 0.016, 0.04)) * above
        s[f"browDown{name}"] = vec(dx=-side * 0.0025 * down, dy=-0.0045 * down, dz=0.001 * down)
        sneer = _gauss(f.v, (side * 0.012, -0.03, 0.1), (0.009, 0.014, 0.02)) * f.skin
        sneer_brow = _gauss(f.v, (side * 0.012, 0.018, 0.09), (0.01, 0.01, 0.04)) * above
        s[f"noseSneer{name}"] = vec(dy=0.004 * sneer - 0.0015 * sneer_brow, dz=-0.0005 * sneer)
        squint_cheek = _gauss(f.v, (side * 0.032, -0.022, 0.08), (0.016, 0.013, 0.03)) * f.skin
        s[f"cheekSquint{name}"] = vec(dy=0.004 * squint_cheek, dz=0.001 * squint_cheek) + f.lid(side, 0.0, 0.22)
        s[f"eyeBlink{name}"] = f.lid(side, 0.78, 0.22)
        s[f"eyeWide{name}"] = f.lid(side, -0.35, -0.06)
        s[f"eyeSquint{name}"] = f.lid(side, 0.15, 0.38) + vec(dy=0.0015 * squint_cheek)
        look_v, look_h = 22 * DEG, 25 * DEG  # the lids follow the gaze part of the way
        s[f"eyeLookUp{name}"] = f.eyeball(side, pitch=look_v) + f.lid(side, 0, 0, -0.45 * look_v, 0.15 * look_v)
        s[f"eyeLookDown{name}"] = f.eyeball(side, pitch=-look_v) + f.lid(side, 0, 0, 0.6 * look_v, -0.25 * look_v)
        s[f"eyeLookIn{name}"] = f.eyeball(side, yaw=-side * look_h)  # toward the nose
        s[f"eyeLookOut{name}"] = f.eyeball(side, yaw=side * look_h)
    return s


def build_basis(rig: HeadRig) -> tuple[list[str], np.ndarray]:
    """All 52 ARKit shapes (Apple's order) as a K × V × 3 float32 basis of offsets from the neutral."""
    f = _Fields(rig)
    shapes = {**_mouth_shapes(f), **_upper_shapes(f)}
    missing = [n for n in ARKIT_BLENDSHAPES if n not in shapes]
    assert not missing, f"blendshape fields missing for {missing}"
    basis = np.stack([shapes[n] for n in ARKIT_BLENDSHAPES]).astype(np.float32)
    return list(ARKIT_BLENDSHAPES), basis
