"""The default head, generated procedurally: no third-party mesh, nothing downloaded.

Route: a signed distance field (smooth unions of ellipsoids, capsules and round cones for skull, face, jaw,
cheeks, nose, brow ridge, lips, ears and neck; a slit carved for the mouth into an oral cavity with teeth and a
tongue; pockets and almond-shaped openings carved for the eyes) is sampled on a graded grid (about 1 mm cells
around eyes, nose and mouth, 4 mm elsewhere), meshed by marching cubes, Taubin-smoothed, and the lips are
"zipped" so that they touch in the neutral pose while staying separate surfaces. Eyeballs are separate UV
spheres. The 52 ARKit blendshapes are displacement fields evaluated at the vertices (``blendshapes.py``).

Coordinates: Y up, face looking along +Z, metres, origin near the centre of the head; the avatar's own left is
+X (ARKit's face anchor convention), so ``eyeBlinkLeft`` closes the eye at +X.

Regenerate the committed template with ``python -m speechmesh.face.default --out service/speechmesh/assets/default_head.npz``
(the command lives in :mod:`speechmesh.face.default`, which builds on this module, so this one imports nothing above it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import sdf

DEG = np.pi / 180.0


@dataclass(frozen=True)
class HeadGeometry:
    """Anchor points and sizes shared by the mesh generator and the blendshape fields (metres, radians)."""

    eye_x: float = 0.032
    eye_y: float = 0.0
    eye_z: float = 0.070
    eye_radius: float = 0.012
    lid_thickness: float = 0.0035
    pocket_gap: float = 0.0009
    fissure_half_width: float = 62 * DEG  # azimuth of the eye corners from the gaze axis
    fissure_upper: float = 21 * DEG  # elevation of the upper lid margin over the pupil
    fissure_lower: float = 13 * DEG  # depression of the lower lid margin
    fissure_tilt: float = 2 * DEG  # outer corner slightly higher than the inner one
    mouth_y: float = -0.068
    lip_front_z: float = 0.097
    mouth_half_width: float = 0.024
    lip_arc_depth: float = 0.016  # how far the corners sit behind the lip front
    slit_half_gap: float = 0.0015  # half height of the carved mouth slit before the lips are zipped
    slit_center_z: float = 0.040
    slit_axes: tuple[float, float] = (0.027, 0.075)
    slit_min_z: float = 0.045
    cavity_center_z: float = 0.050
    cavity_axes: tuple[float, float] = (0.024, 0.033)
    hinge: tuple[float, float, float] = (0.0, -0.018, -0.004)  # jaw rotation axis (parallel to X)
    jaw_open_angle: float = 14 * DEG
    neck_cut_y: float = -0.165

    def eye_center(self, side: int) -> np.ndarray:
        """Centre of the left (side=+1, +X) or right (side=-1) eyeball."""
        return np.array([side * self.eye_x, self.eye_y, self.eye_z])

    def lip_arc_z(self, x: np.ndarray) -> np.ndarray:
        """Depth of the lip front at lateral position ``x`` (the mouth wraps around the dental arch)."""
        t = np.clip(np.abs(x) / self.mouth_half_width, 0.0, 1.5)
        return self.lip_front_z - self.lip_arc_depth * t * t

    def fissure_margins(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Elevation of the upper and lower lid margins at eye azimuth ``theta`` (positive = temporal)."""
        t = np.clip(theta / self.fissure_half_width, -1.0, 1.0)
        open_ = np.maximum(1.0 - t * t, 0.0)
        upper = self.fissure_upper * open_**0.6 + self.fissure_tilt * t
        lower = -self.fissure_lower * open_**0.8 + self.fissure_tilt * t
        return upper, lower

    def slit_footprint(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (approximate) to the mouth slit's outline seen from above (x-z plane)."""
        a, b = self.slit_axes
        q = np.hypot(p[:, 0] / a, (p[:, 2] - self.slit_center_z) / b)
        return np.maximum((q - 1.0) * min(a, b), self.slit_min_z - p[:, 2])


GEOMETRY = HeadGeometry()


def eye_angles(p: np.ndarray, center: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance, azimuth (positive toward the temple) and elevation of points around an eye centre."""
    d = p - center
    r = np.linalg.norm(d, axis=1)
    theta = np.arctan2(side * d[:, 0], d[:, 2])
    phi = np.arcsin(np.clip(d[:, 1] / np.maximum(r, 1e-12), -1.0, 1.0))
    return r, theta, phi


# ---------------------------------------------------------------------------------------------------------------
# The signed distance field


def _mirror(p: np.ndarray) -> np.ndarray:
    q = p.copy()
    q[:, 0] = np.abs(q[:, 0])
    return q


def _lip_tube(p: np.ndarray, g: HeadGeometry, upper: bool) -> np.ndarray:
    xs = np.linspace(-g.mouth_half_width, g.mouth_half_width, 13)
    t = np.abs(xs) / g.mouth_half_width
    if upper:
        radius = 0.0056 - 0.0026 * t**2
        y = g.mouth_y + 0.0046 - 0.0016 * t**2 + 0.0009 * np.exp(-((xs / 0.004) ** 2))  # cupid's bow tubercle
        z = g.lip_arc_z(xs) - radius
    else:
        radius = 0.0066 - 0.0034 * t**2
        y = g.mouth_y - 0.0058 + 0.0026 * t**2
        z = g.lip_arc_z(xs) - radius - 0.0012
    pts = np.stack([xs, y, z], axis=1)
    return sdf.polyline(p, pts, radius)


def _skin(p: np.ndarray, g: HeadGeometry) -> np.ndarray:
    m = _mirror(p)  # bilateral parts are written for +X and mirrored
    d = sdf.ellipsoid(p, (0.0, 0.026, -0.008), (0.076, 0.092, 0.1))  # cranium
    d = sdf.smin(d, sdf.ellipsoid(p, (0.0, -0.035, 0.03), (0.062, 0.055, 0.062)), 0.02)  # mid face
    d = sdf.smin(d, sdf.ellipsoid(m, (0.035, 0.0, 0.055), (0.026, 0.025, 0.028)), 0.016)  # orbits
    d = sdf.smin(d, sdf.ellipsoid(m, (0.045, -0.012, 0.056), (0.02, 0.013, 0.022)), 0.02)  # cheekbones
    d = sdf.smin(d, sdf.ellipsoid(m, (0.035, -0.04, 0.06), (0.023, 0.026, 0.026)), 0.02)  # cheeks
    d = sdf.smin(d, sdf.ellipsoid(m, (0.05, -0.058, 0.02), (0.018, 0.032, 0.032)), 0.02)  # masseters
    d = sdf.smin(d, sdf.ellipsoid(p, (0.0, -0.068, 0.058), (0.034, 0.03, 0.036)), 0.01)  # muzzle
    d = sdf.smin(d, sdf.ellipsoid(p, (0.0, -0.101, 0.071), (0.019, 0.017, 0.016)), 0.012)  # chin
    d = sdf.smin(d, sdf.ellipsoid(p, (0.0, -0.086, 0.03), (0.05, 0.03, 0.048)), 0.02)  # mandible body
    d = sdf.smin(d, sdf.ellipsoid(m, (0.052, -0.078, 0.0), (0.013, 0.022, 0.02)), 0.015)  # jaw angles
    d = sdf.smin(d, sdf.round_cone(p, (0.0, -0.07, -0.022), (0.0, -0.2, -0.03), 0.054, 0.058), 0.03)  # neck
    # brow ridge: a bar over each orbit that meets over the nose
    d = sdf.smin(d, sdf.round_cone(m, (0.0, 0.021, 0.087), (0.05, 0.019, 0.072), 0.0085, 0.007), 0.016)
    # nose: bridge, tip, wings
    d = sdf.smin(d, sdf.round_cone(p, (0.0, 0.012, 0.086), (0.0, -0.027, 0.105), 0.0062, 0.0072), 0.008)
    d = sdf.smin(d, sdf.ellipsoid(p, (0.0, -0.032, 0.105), (0.0092, 0.0085, 0.009)), 0.005)
    d = sdf.smin(d, sdf.ellipsoid(m, (0.0105, -0.039, 0.095), (0.0068, 0.0058, 0.0078)), 0.006)
    # lips
    d = sdf.smin(d, _lip_tube(p, g, upper=True), 0.004)
    d = sdf.smin(d, _lip_tube(p, g, upper=False), 0.004)
    # ears
    ear = sdf.ellipsoid(sdf.rotate_y(m, (0.074, -0.004, -0.008), -0.35), (0.074, -0.004, -0.008), (0.007, 0.029, 0.017))
    d = sdf.smin(d, ear, 0.006)
    d = sdf.smax(d, -sdf.ellipsoid(m, (0.081, -0.008, -0.004), (0.0035, 0.012, 0.008)), 0.003)  # concha
    return d


def _eye_cuts(p: np.ndarray, d: np.ndarray, g: HeadGeometry) -> np.ndarray:
    for side in (1, -1):
        c = g.eye_center(side)
        r, theta, phi = eye_angles(p, c, side)
        forward = np.arccos(np.clip((p[:, 2] - c[2]) / np.maximum(r, 1e-12), -1.0, 1.0))
        lid = np.maximum(r - (g.eye_radius + g.lid_thickness), (forward - 80 * DEG) * r)
        d = sdf.smin(d, lid, 0.003)
        upper, lower = g.fissure_margins(theta)
        opening = np.maximum.reduce(
            [(phi - upper) * r, (lower - phi) * r, (np.abs(theta) - g.fissure_half_width) * r, r - 0.022]
        )
        d = sdf.smax(d, -opening, 0.001)
        d = sdf.smax(d, -(r - (g.eye_radius + g.pocket_gap)), 0.0005)
    return d


def _teeth(p: np.ndarray, g: HeadGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Upper and lower dental arches: a shell around the dental ellipse, edges rounded, rooted in the gums."""
    y = p[:, 1] - g.mouth_y

    def arch(a: float, b: float) -> np.ndarray:
        shell = np.abs((np.hypot(p[:, 0] / a, (p[:, 2] - 0.050) / b) - 1.0) * a) - 0.0021
        return sdf.smax(shell, 0.040 - p[:, 2], 0.002)

    # the upper incisors reach just below the lip line in front of the lower ones (overbite and overjet)
    upper = sdf.smax(sdf.smax(arch(0.019, 0.028), -0.0025 - y, 0.0012), y - 0.022, 0.002)
    lower = sdf.smax(sdf.smax(arch(0.0172, 0.0255), y + 0.006, 0.0012), -0.026 - y, 0.002)
    return upper, lower


def _mouth(p: np.ndarray, d: np.ndarray, g: HeadGeometry) -> np.ndarray:
    y = p[:, 1] - g.mouth_y
    slit = np.maximum(np.abs(y) - g.slit_half_gap, g.slit_footprint(p))
    d = np.maximum(d, -slit)
    a, b = g.cavity_axes
    cav_xz = (np.hypot(p[:, 0] / a, (p[:, 2] - g.cavity_center_z) / b) - 1.0) * min(a, b)
    cavity = sdf.smax(cav_xz, np.abs(y + 0.002) - 0.017, 0.005)
    d = sdf.smax(d, -cavity, 0.003)
    upper_teeth, lower_teeth = _teeth(p, g)
    d = sdf.smin(d, upper_teeth, 0.0015)
    d = sdf.smin(d, lower_teeth, 0.0015)
    tongue = sdf.ellipsoid(p, (0.0, g.mouth_y - 0.012, 0.044), (0.0145, 0.0065, 0.027))
    d = sdf.smin(d, tongue, 0.003)
    # nostrils
    d = sdf.smax(d, -sdf.ellipsoid(_mirror(p), (0.0058, -0.0425, 0.1002), (0.0028, 0.0019, 0.0046)), 0.001)
    return d


def head_sdf(p: np.ndarray, g: HeadGeometry = GEOMETRY) -> np.ndarray:
    """Signed distance of the whole head surface (skin, lids, mouth cavity, teeth, tongue) at points ``p``."""
    d = _skin(p, g)
    d = _eye_cuts(p, d, g)
    d = _mouth(p, d, g)
    return sdf.smax(d, g.neck_cut_y - p[:, 1], 0.004)


def part_distances(p: np.ndarray, g: HeadGeometry = GEOMETRY) -> dict[str, np.ndarray]:
    """Distances to the parts the renderer and the blendshapes tell apart (teeth, tongue, cavity)."""
    y = p[:, 1] - g.mouth_y
    upper_teeth, lower_teeth = _teeth(p, g)
    a, b = g.cavity_axes
    cav_xz = (np.hypot(p[:, 0] / a, (p[:, 2] - g.cavity_center_z) / b) - 1.0) * min(a, b)
    return {
        "teeth_upper": upper_teeth,
        "teeth_lower": lower_teeth,
        "tongue": sdf.ellipsoid(p, (0.0, g.mouth_y - 0.012, 0.044), (0.0145, 0.0065, 0.027)),
        "cavity": sdf.smax(cav_xz, np.abs(y + 0.002) - 0.017, 0.005),
    }


# ---------------------------------------------------------------------------------------------------------------
# Meshing


def graded_axis(lo: float, hi: float, bands: list[tuple[float, float, float]], coarse: float) -> np.ndarray:
    """Sample positions from ``lo`` to ``hi``: spacing ``h`` inside each (a, b, h) band, growing 25 %/unit outside."""

    def spacing(x: float) -> float:
        h = coarse
        for a, b, hb in bands:
            dist = max(a - x, 0.0, x - b)
            h = min(h, hb + 0.25 * dist)
        return h

    xs = [lo]
    while xs[-1] < hi:
        xs.append(xs[-1] + spacing(xs[-1]))
    return np.asarray(xs)


def _grid_axes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fine = 0.00105
    ax = graded_axis(-0.095, 0.095, [(-0.052, 0.052, fine), (-0.088, -0.068, 0.0016), (0.068, 0.088, 0.0016)], 0.0042)
    ay = graded_axis(-0.195, 0.128, [(-0.098, 0.03, fine)], 0.0042)
    az = graded_axis(-0.118, 0.125, [(0.012, 0.125, fine), (-0.03, 0.012, 0.0016)], 0.0042)
    return ax, ay, az


def _largest_component(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(verts)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    adj = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(adj, directed=False)
    keep_label = np.bincount(labels).argmax()
    keep = labels == keep_label
    remap = -np.ones(n, dtype=np.int64)
    remap[keep] = np.arange(keep.sum())
    f = remap[faces]
    return verts[keep], f[(f >= 0).all(axis=1)]


def vertex_adjacency(faces: np.ndarray, n: int):
    """Row-normalised uniform Laplacian operator (sparse) for smoothing."""
    from scipy.sparse import coo_matrix, diags

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    a = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a.data[:] = 1.0
    deg = np.asarray(a.sum(axis=1)).ravel()
    return diags(1.0 / np.maximum(deg, 1.0)) @ a


def taubin_smooth(verts: np.ndarray, faces: np.ndarray, iterations: int, lam: float = 0.5, mu: float = -0.53):
    """Taubin λ/μ smoothing: removes marching-cubes terracing without shrinking the surface."""
    w = vertex_adjacency(faces, len(verts))
    v = verts.copy()
    for _ in range(iterations):
        v = v + lam * (w @ v - v)
        v = v + mu * (w @ v - v)
    return v


def field_gradient(p: np.ndarray, g: HeadGeometry, h: float = 1e-4) -> np.ndarray:
    """Central-difference gradient of the head field."""
    grads = []
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        grads.append((head_sdf(p + e, g) - head_sdf(p - e, g)) / (2 * h))
    return np.stack(grads, axis=1)


def relax_onto_surface(verts: np.ndarray, faces: np.ndarray, g: HeadGeometry, iterations: int) -> np.ndarray:
    """Even out the triangles without losing shape: tangential Laplacian steps, each followed by a Newton step
    back onto the field's zero level (so the surface stays the designed one, not a smoothed copy)."""
    w = vertex_adjacency(faces, len(verts))
    v = verts.copy()
    for _ in range(iterations):
        n = vertex_normals(v, faces)
        step = w @ v - v
        step -= (step * n).sum(1, keepdims=True) * n
        v = v + 0.6 * step
        for _ in range(2):
            d = head_sdf(v, g)
            grad = field_gradient(v, g)
            v = v - (d / np.maximum((grad * grad).sum(1), 1e-12))[:, None] * grad
    return v


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted smooth vertex normals."""
    v = verts.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def _zip_lips(v: np.ndarray, g: HeadGeometry, eps: float = 0.00008, band: float = 0.006) -> np.ndarray:
    """Close the carved slit so the lips touch in the neutral pose (monotonic squeeze along Y near the mouth)."""
    e = v[:, 1] - g.mouth_y
    a = np.abs(e)
    gap = g.slit_half_gap
    squeezed = np.where(
        a <= gap, a * (eps / gap), np.where(a < gap + band, eps + (a - gap) * (gap + band - eps) / band, a)
    )
    w = (1.0 - smoothstep(0.0, 0.003, g.slit_footprint(v))) * smoothstep(0.077, 0.082, v[:, 2])
    w *= smoothstep(0.0005, 0.002, np.minimum(*_teeth(v, g)))  # the teeth behind the lips keep their shape
    out = v.copy()
    out[:, 1] = g.mouth_y + np.sign(e) * (a + w * (squeezed - a))
    return out


def smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def eyeball_mesh(center: np.ndarray, radius: float, rings: int = 18, segments: int = 28):
    """UV sphere with its pole on the gaze axis (+Z), a slight corneal bulge, and polar angle per vertex."""
    polar = np.linspace(0.0, np.pi, rings + 1)[1:-1]
    az = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    pp, aa = np.meshgrid(polar, az, indexing="ij")
    pp = np.concatenate([[0.0], pp.ravel(), [np.pi]])
    aa = np.concatenate([[0.0], aa.ravel(), [0.0]])
    r = radius * (1.0 + 0.045 * np.clip((np.cos(pp) - 0.82) / 0.18, 0.0, 1.0) ** 2)
    d = np.stack([np.sin(pp) * np.cos(aa), np.sin(pp) * np.sin(aa), np.cos(pp)], axis=1)
    verts = center + r[:, None] * d
    faces = []
    for j in range(segments):  # front cap
        faces.append((0, 1 + j, 1 + (j + 1) % segments))
    for i in range(rings - 2):
        for j in range(segments):
            a0 = 1 + i * segments + j
            a1 = 1 + i * segments + (j + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            faces += [(a0, b0, b1), (a0, b1, a1)]
    last = len(verts) - 1
    base = 1 + (rings - 2) * segments
    for j in range(segments):
        faces.append((last, base + (j + 1) % segments, base + j))
    faces = np.asarray(faces, dtype=np.int64)
    uv = np.stack([aa / (2 * np.pi), 1.0 - pp / np.pi], axis=1)
    return verts, faces, pp, uv


@dataclass
class HeadRig:
    """The meshed head plus the per-vertex labels the blendshape fields read."""

    vertices: np.ndarray  # V × 3 float64, neutral (lips zipped)
    faces: np.ndarray  # F × 3 int64
    normals: np.ndarray
    pre_zip: np.ndarray  # positions before the lips were zipped (decides upper vs lower lip)
    part: np.ndarray  # 0 skin, 1 left eyeball, 2 right eyeball
    eye_polar: np.ndarray  # polar angle from the gaze axis, eyeball vertices only (nan elsewhere)
    masks: dict[str, np.ndarray] = field(default_factory=dict)
    geometry: HeadGeometry = GEOMETRY


def _sample_field(ax: np.ndarray, ay: np.ndarray, az: np.ndarray, g: HeadGeometry, step: int = 3) -> np.ndarray:
    """The field on the graded grid, evaluated exactly only within a band around the surface.

    A coarse pass (every ``step``-th sample) is interpolated everywhere; samples whose interpolated distance is
    within ~2 coarse cells of zero are evaluated exactly. Far samples only need the right sign.
    """
    from scipy.interpolate import RegularGridInterpolator

    def sub(a: np.ndarray) -> np.ndarray:
        idx = np.unique(np.r_[np.arange(0, len(a), step), len(a) - 1])
        return a[idx]

    cx, cy, cz = sub(ax), sub(ay), sub(az)
    cp = np.stack([m.ravel() for m in np.meshgrid(cx, cy, cz, indexing="ij")], axis=1)
    coarse = head_sdf(cp, g).reshape(len(cx), len(cy), len(cz))
    interp = RegularGridInterpolator((cx, cy, cz), coarse)

    def cell(a: np.ndarray, c: np.ndarray) -> np.ndarray:  # local coarse spacing at each fine sample
        return np.diff(c)[np.clip(np.searchsorted(c, a) - 1, 0, len(c) - 2)]

    hx, hy, hz = cell(ax, cx), cell(ay, cy), cell(az, cz)
    vol = np.empty((len(ax), len(ay), len(az)))
    yy, zz = np.meshgrid(ay, az, indexing="ij")
    margin_yz = hy[:, None] ** 2 + hz[None, :] ** 2
    for i, x in enumerate(ax):  # one x-slab at a time keeps memory small
        pts = np.stack([np.full(yy.size, x), yy.ravel(), zz.ravel()], axis=1)
        approx = interp(pts)
        margin = 2.0 * np.sqrt(hx[i] ** 2 + margin_yz.ravel())
        near = np.abs(approx) < margin
        approx[near] = head_sdf(pts[near], g)
        vol[i] = approx.reshape(yy.shape)
    return vol


def _importance(v: np.ndarray, g: HeadGeometry) -> np.ndarray:
    """How strongly decimation should keep density: high at lips, lids and nose, moderate on the face."""
    imp = np.ones(len(v))
    face = (v[:, 2] > 0.01) & (np.abs(v[:, 0]) < 0.065) & (v[:, 1] > -0.13) & (v[:, 1] < 0.06)
    imp[face] = 4.0
    xc = np.clip(v[:, 0], -g.mouth_half_width, g.mouth_half_width)
    lip = np.stack([xc, np.full(len(v), g.mouth_y), g.lip_arc_z(xc)], axis=1)
    d_mouth = np.linalg.norm(v - lip, axis=1)
    imp = np.maximum(imp, 1.0 + 30.0 * np.exp(-((d_mouth / 0.008) ** 2)))
    for side in (1, -1):
        c = g.eye_center(side)
        r, theta, _ = eye_angles(v, c, side)
        lids = np.exp(-(((r - g.eye_radius - 0.0025) / 0.005) ** 2)) * (v[:, 2] > c[2] - 0.003)
        imp = np.maximum(imp, 1.0 + 45.0 * lids * (np.abs(theta) < g.fissure_half_width + 0.3))
        _, _, phi = eye_angles(v, c, side)
        up_m, lo_m = g.fissure_margins(theta)
        near_margin = np.minimum(np.abs(phi - up_m), np.abs(phi - lo_m)) < 5 * DEG
        rim = near_margin & (r < g.eye_radius + 0.005) & (np.abs(theta) < 0.8 * g.fissure_half_width)
        imp[rim & (v[:, 2] > c[2])] = 200.0  # the margins must stay dense so the lids close cleanly
    teeth = np.minimum(*_teeth(v, g))
    imp = np.maximum(imp, 1.0 + 25.0 * np.exp(-((np.maximum(teeth, 0.0) / 0.002) ** 2)))
    d_nose = np.linalg.norm((v - np.array([0.0, -0.036, 0.1])) / np.array([1.6, 1.0, 1.0]), axis=1)
    return np.maximum(imp, 1.0 + 12.0 * np.exp(-((d_nose / 0.012) ** 2)))


def build_rig(g: HeadGeometry = GEOMETRY, skin_vertices: int = 11000, relax_iterations: int = 8) -> HeadRig:
    """Sample the field, mesh it, decimate and smooth it, zip the lips and add the eyeballs."""
    from .decimate import decimate

    ax, ay, az = _grid_axes()
    vol = _sample_field(ax, ay, az, g).astype(np.float32)
    from skimage.measure import marching_cubes  # only to build the head anew (the training extra), never to serve it

    vi, faces, _, _ = marching_cubes(vol, level=0.0, allow_degenerate=False)
    verts = np.stack(
        [np.interp(vi[:, 0], np.arange(len(ax)), ax), np.interp(vi[:, 1], np.arange(len(ay)), ay),
         np.interp(vi[:, 2], np.arange(len(az)), az)], axis=1,
    )  # fmt: skip
    verts, faces = _largest_component(verts, faces.astype(np.int64))
    # marching cubes winds triangles by the field gradient; make them face outward
    signed = np.einsum("ij,ij->i", verts[faces[:, 0]], np.cross(verts[faces[:, 1]], verts[faces[:, 2]])).sum()
    if signed < 0:
        faces = faces[:, ::-1].copy()
    verts = taubin_smooth(verts, faces, 2)  # raw marching-cubes slivers have noisy normals that block collapses
    verts, faces, _ = decimate(verts, faces, skin_vertices, importance=_importance(verts, g))
    verts = relax_onto_surface(verts, faces, g, iterations=relax_iterations)
    pre_zip = verts
    verts = _zip_lips(verts, g)
    n_skin = len(verts)

    part = [np.zeros(n_skin, dtype=np.int8)]
    polar = [np.full(n_skin, np.nan)]
    all_v, all_f, offset = [verts], [faces], n_skin
    for code, side in ((1, 1), (2, -1)):
        ev, ef, ep, _ = eyeball_mesh(g.eye_center(side), g.eye_radius)
        all_v.append(ev)
        all_f.append(ef + offset)
        part.append(np.full(len(ev), code, dtype=np.int8))
        polar.append(ep)
        offset += len(ev)
    v = np.concatenate(all_v)
    f = np.concatenate(all_f)
    pre = np.concatenate([pre_zip] + all_v[1:])
    rig = HeadRig(
        vertices=v, faces=f, normals=vertex_normals(v, f), pre_zip=pre, part=np.concatenate(part),
        eye_polar=np.concatenate(polar), geometry=g,
    )  # fmt: skip
    rig.masks = _part_masks(rig)
    return rig


def _part_masks(rig: HeadRig) -> dict[str, np.ndarray]:
    g = rig.geometry
    skin = rig.part == 0
    dist = part_distances(rig.pre_zip, g)
    masks = {"skin": skin}
    for name in ("teeth_upper", "teeth_lower", "tongue"):
        masks[name] = skin & (dist[name] < 0.0006)
    # inside the mouth = on the carved surfaces, well inside the uncarved skin, around the mouth
    pz = rig.pre_zip
    carved = _skin(pz, g) < -0.0015
    near_mouth = ((g.slit_footprint(pz) < 0.004) | (dist["cavity"] < 0.004)) & (np.abs(pz[:, 1] - g.mouth_y) < 0.03)
    inside_mouth = skin & carved & near_mouth
    masks["mouth_inner"] = inside_mouth & ~masks["teeth_upper"] & ~masks["teeth_lower"] & ~masks["tongue"]
    masks["upper_side"] = rig.pre_zip[:, 1] > g.mouth_y
    p = rig.pre_zip
    e = p[:, 1] - g.mouth_y
    height = np.where(e > 0, 0.0085, 0.0105)
    masks["lips"] = skin & (p[:, 2] > 0.079) & ((p[:, 0] / 0.0265) ** 2 + (e / height) ** 2 < 1.0)
    ax_ = np.abs(p[:, 0])
    brow_y = 0.021 + 0.006 * (1.0 - ((ax_ - 0.034) / 0.026) ** 2)
    brow_h = 0.0042 - 0.0022 * np.clip((ax_ - 0.012) / 0.044, 0.0, 1.0)
    masks["brows"] = (
        skin
        & (p[:, 2] > 0.06)
        & (rig.normals[:, 2] > 0.25)
        & (ax_ > 0.009)
        & (ax_ < 0.057)
        & (np.abs(p[:, 1] - brow_y) < brow_h)
    )
    eye = rig.part > 0
    masks["mouth_inner"] &= ~masks["lips"]
    masks["eyeballs"] = eye
    masks["iris"] = eye & (rig.eye_polar < 0.52)
    masks["pupil"] = eye & (rig.eye_polar < 0.2)
    return masks


def head_landmarks(rig: HeadRig) -> dict[str, int]:
    """Named vertices: lip midpoints on the contact line, mouth corners, inner brows, lid margins over the pupils."""
    g = rig.geometry
    v, m = rig.pre_zip, rig.masks
    skin = m["skin"]
    e = v[:, 1] - g.mouth_y
    in_slit = skin & (np.abs(e) < g.slit_half_gap + 0.0005) & (g.slit_footprint(v) < 0.0005) & (v[:, 2] > 0.079)
    contact = in_slit & (np.abs(e) < g.slit_half_gap + 0.00015)  # the flat faces where the lips touch
    mid = np.abs(v[:, 0]) < 0.0025

    def pick(mask: np.ndarray, score: np.ndarray) -> int:
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            raise ValueError("default head: a landmark's search region is empty (generator bug)")
        return int(idx[np.argmax(score[idx])])

    marks = {
        "upper_lip_mid": pick(contact & mid & (e > 0), v[:, 2] - 3 * np.abs(v[:, 0])),
        "lower_lip_mid": pick(contact & mid & (e < 0), v[:, 2] - 3 * np.abs(v[:, 0])),
        "mouth_corner_l": pick(in_slit, v[:, 0]),
        "mouth_corner_r": pick(in_slit, -v[:, 0]),
    }
    brows = m["brows"]
    for tag, side in (("l", 1), ("r", -1)):
        marks[f"brow_inner_{tag}"] = pick(brows & (side * v[:, 0] > 0), -np.abs(v[:, 0]) + 0.2 * v[:, 2])
        c = g.eye_center(side)
        r, theta, phi = eye_angles(v, c, side)
        up_m, lo_m = g.fissure_margins(theta)
        # on the rim where the lid margin meets the eyeball pocket, nearest the gaze meridian, so that closed
        # lids bring the pair together
        ring = skin & (np.abs(theta) < 12 * DEG) & (r > g.eye_radius + 0.0006) & (r < g.eye_radius + 0.0028)
        ring &= v[:, 2] > c[2]
        lat = 0.35 * np.abs(theta) / DEG
        marks[f"upper_lid_{tag}"] = pick(ring & (phi > 0.5 * (up_m + lo_m)), -np.abs(phi - up_m) / DEG - lat)
        th_up = theta[marks[f"upper_lid_{tag}"]]  # the lower landmark sits straight below the upper one
        lat_lo = 0.35 * np.abs(theta - th_up) / DEG
        marks[f"lower_lid_{tag}"] = pick(ring & (phi < 0.5 * (up_m + lo_m)), -np.abs(phi - lo_m) / DEG - lat_lo)
    return marks
