"""Offscreen software renderer (numpy z-buffer rasteriser, smooth shading) for judging faces without a display.

``python -m speechmesh.face.render`` writes docs/images/head_neutral.png and docs/images/head_blendshapes.png
from the committed default head. Everything is vectorised: triangles are binned by screen size, every candidate
pixel of every triangle is tested at once, and the nearest fragment per pixel wins by a sort.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .template import Template

SKIN = (0.86, 0.68, 0.57)
PALETTE: dict[str, tuple[float, float, float]] = {
    "brows": (0.33, 0.22, 0.16),
    "lips": (0.74, 0.40, 0.39),
    "mouth_inner": (0.22, 0.05, 0.06),
    "tongue": (0.58, 0.26, 0.28),
    "teeth": (0.93, 0.91, 0.84),
    "eyeballs": (0.93, 0.92, 0.9),
    "iris": (0.28, 0.42, 0.55),
    "pupil": (0.03, 0.03, 0.04),
}  # later entries paint over earlier ones


@dataclass(frozen=True)
class Camera:
    """A perspective camera orbiting ``target``: yaw turns toward the avatar's left (+X), pitch looks down."""

    target: tuple[float, float, float] = (0.0, -0.02, 0.02)
    distance: float = 0.75
    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    fov_deg: float = 22.0

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        yaw, pitch = np.radians(self.yaw_deg), np.radians(self.pitch_deg)
        direction = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
        eye = np.asarray(self.target) + self.distance * direction
        fwd = -direction
        right = np.cross(fwd, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        return eye, right, up, fwd


def vertex_colors(template: Template) -> np.ndarray:
    """Per-vertex colours from a template's regions (skin where no region says otherwise)."""
    colors = np.tile(np.asarray(SKIN), (template.n_vertices, 1))
    for name, rgb in PALETTE.items():
        idx = template.regions.get(name)
        if idx is None and name == "teeth":
            parts = [template.regions[k] for k in ("teeth_upper", "teeth_lower") if k in template.regions]
            idx = np.concatenate(parts) if parts else None
        if idx is not None and len(idx):
            colors[np.asarray(idx)] = rgb
    return colors


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = verts.astype(np.float64)
    fn = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)


def project(points: np.ndarray, camera: Camera | None = None, size: tuple[int, int] = (512, 512)) -> np.ndarray:
    """Pixel coordinates (x right, y down) of 3D points in an image rendered with the same camera and size."""
    cam = camera or Camera()
    eye, right, up, fwd = cam.basis()
    rel = np.atleast_2d(np.asarray(points, dtype=np.float64)) - eye
    focal = 0.5 * size[1] / np.tan(np.radians(cam.fov_deg) / 2)
    z = rel @ fwd
    return np.stack([0.5 * size[0] + focal * (rel @ right) / z, 0.5 * size[1] - focal * (rel @ up) / z], axis=1)


def _fragments(sx: np.ndarray, sy: np.ndarray, tri: np.ndarray, width: int, height: int, span: int):
    """All covered pixel centres of triangles whose bounding box fits in ``span`` pixels."""
    x0 = np.floor(sx.min(1)).astype(np.int64)
    y0 = np.floor(sy.min(1)).astype(np.int64)
    off = np.arange(span)
    px = (x0[:, None, None] + off[None, None, :]).repeat(span, axis=1)
    py = (y0[:, None, None] + off[None, :, None]).repeat(span, axis=2)
    cx, cy = px + 0.5, py + 0.5
    ax, ay = sx[:, 0, None, None], sy[:, 0, None, None]
    bx, by = sx[:, 1, None, None], sy[:, 1, None, None]
    qx, qy = sx[:, 2, None, None], sy[:, 2, None, None]
    area = (bx - ax) * (qy - ay) - (by - ay) * (qx - ax)
    w0 = ((bx - cx) * (qy - cy) - (by - cy) * (qx - cx)) / area
    w1 = ((qx - cx) * (ay - cy) - (qy - cy) * (ax - cx)) / area
    w2 = 1.0 - w0 - w1
    inside = (w0 >= -1e-6) & (w1 >= -1e-6) & (w2 >= -1e-6) & (px >= 0) & (py >= 0) & (px < width) & (py < height)
    t, iy, ix = np.nonzero(inside)
    pix = py[t, iy, ix] * width + px[t, iy, ix]
    bary = np.stack([w0[t, iy, ix], w1[t, iy, ix], w2[t, iy, ix]], axis=1)
    return tri[t], pix, bary


def render(
    vertices: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray | None = None,
    camera: Camera | None = None,
    size: tuple[int, int] = (512, 512),
    supersample: int = 2,
    background: tuple[float, float, float] = (0.93, 0.94, 0.96),
) -> np.ndarray:
    """Render a mesh to an H × W × 3 uint8 image (no display, no GPU)."""
    cam = camera or Camera()
    width, height = size[0] * supersample, size[1] * supersample
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    col = np.tile(np.asarray(SKIN), (len(v), 1)) if colors is None else np.asarray(colors, dtype=np.float64)
    normals = vertex_normals(v, f)
    eye, right, up, fwd = cam.basis()
    rel = v - eye
    xc, yc, zc = rel @ right, rel @ up, rel @ fwd
    focal = 0.5 * height / np.tan(np.radians(cam.fov_deg) / 2)
    sx = 0.5 * width + focal * xc / zc
    sy = 0.5 * height - focal * yc / zc

    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    facing = (fn * (eye - v[f].mean(axis=1))).sum(1) > 0
    tris = np.flatnonzero(facing & (zc[f] > 1e-3).all(axis=1))
    tsx, tsy = sx[f[tris]], sy[f[tris]]
    extent = np.maximum(np.ceil(tsx.max(1)) - np.floor(tsx.min(1)), np.ceil(tsy.max(1)) - np.floor(tsy.min(1))) + 1
    frag_t, frag_p, frag_b = [], [], []
    lo = 0
    for span in (4, 8, 16, 32, 64, 128, 256, 512, 1024):
        group = np.flatnonzero((extent > lo) & (extent <= span))
        lo = span
        step = max(1, 2_000_000 // (span * span))
        for s in range(0, len(group), step):
            g = group[s : s + step]
            t, p, b = _fragments(tsx[g], tsy[g], tris[g], width, height, span)
            frag_t.append(t)
            frag_p.append(p)
            frag_b.append(b)
    img = np.tile(np.asarray(background), (height * width, 1))
    grad = np.linspace(1.0, 0.82, height)[:, None].repeat(width, axis=1).ravel()
    img *= grad[:, None]
    if frag_t:
        t = np.concatenate(frag_t)
        p = np.concatenate(frag_p)
        b = np.concatenate(frag_b)
        depth = (zc[f[t]] * b).sum(1)
        order = np.lexsort((depth, p))
        first = np.r_[True, p[order][1:] != p[order][:-1]]
        win = order[first]
        t, p, b = t[win], p[win], b[win]
        n = (normals[f[t]] * b[:, :, None]).sum(1)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
        c = (col[f[t]] * b[:, :, None]).sum(1)
        pos = (v[f[t]] * b[:, :, None]).sum(1)
        shaded = _shade(pos, n, c, eye, right, up)
        depth_img = np.full(height * width, np.inf)
        depth_img[p] = depth[win]
        occlusion = _ambient_occlusion(depth_img.reshape(height, width), focal).ravel()[p]
        img[p] = shaded * (1.0 - 0.8 * occlusion)[:, None]
    img = img.reshape(height, width, 3)
    if supersample > 1:
        img = img.reshape(size[1], supersample, size[0], supersample, 3).mean(axis=(1, 3))
    return (np.clip(img, 0.0, 1.0) ** (1 / 1.1) * 255 + 0.5).astype(np.uint8)


def _ambient_occlusion(
    depth: np.ndarray, focal: float, radius_m: float = 0.012, falloff_m: float = 0.01, bias_m: float = 0.004
) -> np.ndarray:
    """Screen-space ambient occlusion from the z-buffer: how much nearer geometry surrounds each pixel.

    Samples a ring of neighbours ``radius_m`` away (in metres at the pixel's depth); a neighbour nearer to the
    camera by up to ``falloff_m`` occludes, so cavities (the inner mouth, nostrils, eye sockets) darken.
    """
    h, w = depth.shape
    finite = np.isfinite(depth)
    d = np.where(finite, depth, 1e6)
    mean_depth = float(np.median(d[finite])) if finite.any() else 1.0
    occ = np.zeros_like(d)
    count = 0
    for scale in (0.5, 1.0):
        r = max(1, int(round(scale * radius_m * focal / mean_depth)))
        for ang in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            dy, dx = int(round(r * np.sin(ang))), int(round(r * np.cos(ang)))
            shifted = np.full_like(d, 1e6)
            ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
            xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
            shifted[yd, xd] = d[ys, xs]
            closer = d - shifted - bias_m  # > 0 where the neighbour is nearer the camera (shallow dips ignored)
            occ += np.clip(closer / falloff_m, 0.0, 1.0) * (closer < 3 * falloff_m)
            count += 1
    return np.clip(occ / count * 1.6, 0.0, 1.0)


def _shade(pos: np.ndarray, n: np.ndarray, c: np.ndarray, eye: np.ndarray, right: np.ndarray, up: np.ndarray):
    view = eye - pos
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    lights = [  # (direction relative to the camera, intensity): key above-left, fill right, rim from behind
        (0.55 * right + 0.6 * up + 0.6 * (eye / np.linalg.norm(eye)), 0.85),
        (-0.7 * right + 0.1 * up + 0.5 * (eye / np.linalg.norm(eye)), 0.3),
        (0.2 * up - 0.9 * (eye / np.linalg.norm(eye)), 0.25),
    ]
    out = 0.22 * c
    for direction, power in lights:
        d = direction / np.linalg.norm(direction)
        lam = np.clip(n @ d, 0.0, None)
        half = d[None, :] + view
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = np.clip((n * half).sum(1), 0.0, None) ** 40
        out = out + power * (lam[:, None] * c + 0.12 * spec[:, None])
    return out


def render_template(
    template: Template,
    weights: dict[str, float] | None = None,
    camera: Camera | None = None,
    size: tuple[int, int] = (512, 512),
    supersample: int = 2,
) -> np.ndarray:
    """Render a template posed by named blendshape weights (unknown names raise TemplateError)."""
    verts = template.vertices.astype(np.float64)
    if weights:
        w = np.zeros(len(template.basis_names), dtype=np.float32)
        for name, value in weights.items():
            if name not in template.basis_names:
                from ..errors import TemplateError

                raise TemplateError(f"template {template.name!r} has no blendshape {name!r}.")
            w[template.basis_names.index(name)] = value
        verts = verts + template.offsets_from_weights(w[None])[0]
    return render(verts, template.faces, vertex_colors(template), camera, size, supersample)


SHEET_SHAPES: tuple[tuple[str, dict[str, float]], ...] = (
    ("neutral", {}),
    ("jawOpen", {"jawOpen": 1.0}),
    ("jawOpen+mouthClose", {"jawOpen": 1.0, "mouthClose": 1.0}),
    ("mouthFunnel", {"mouthFunnel": 1.0}),
    ("mouthPucker", {"mouthPucker": 1.0}),
    ("mouthPressLeft", {"mouthPressLeft": 1.0}),
    ("mouthRollLower", {"mouthRollLower": 1.0}),
    ("mouthRollUpper", {"mouthRollUpper": 1.0}),
    ("mouthShrugLower", {"mouthShrugLower": 1.0}),
    ("mouthShrugUpper", {"mouthShrugUpper": 1.0}),
    ("mouthUpperUpLeft", {"mouthUpperUpLeft": 1.0}),
    ("mouthLowerDownLeft", {"mouthLowerDownLeft": 1.0}),
    ("mouthStretchLeft", {"mouthStretchLeft": 1.0}),
    ("mouthSmileLeft", {"mouthSmileLeft": 1.0}),
    ("mouthSmile L+R", {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}),
    ("mouthFrown L+R", {"mouthFrownLeft": 1.0, "mouthFrownRight": 1.0}),
    ("mouthDimpleLeft", {"mouthDimpleLeft": 1.0}),
    ("mouthLeft", {"mouthLeft": 1.0}),
    ("jawLeft", {"jawLeft": 1.0}),
    ("jawForward", {"jawForward": 1.0}),
    ("cheekPuff", {"cheekPuff": 1.0}),
    ("cheekSquintLeft", {"cheekSquintLeft": 1.0}),
    ("noseSneerLeft", {"noseSneerLeft": 1.0}),
    ("browInnerUp", {"browInnerUp": 1.0}),
    ("browOuterUpLeft", {"browOuterUpLeft": 1.0}),
    ("browDown L+R", {"browDownLeft": 1.0, "browDownRight": 1.0}),
    ("eyeBlinkLeft", {"eyeBlinkLeft": 1.0}),
    ("eyeBlink L+R", {"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0}),
    ("eyeWide L+R", {"eyeWideLeft": 1.0, "eyeWideRight": 1.0}),
    ("eyeSquint L+R", {"eyeSquintLeft": 1.0, "eyeSquintRight": 1.0}),
    ("eyeLookUp L+R", {"eyeLookUpLeft": 1.0, "eyeLookUpRight": 1.0}),
    ("eyeLookOutLeft+InRight", {"eyeLookOutLeft": 1.0, "eyeLookInRight": 1.0}),
    ("tongueOut (+jawOpen .5)", {"tongueOut": 1.0, "jawOpen": 0.5}),
)


def contact_sheet(
    template: Template,
    shapes: tuple[tuple[str, dict[str, float]], ...] = SHEET_SHAPES,
    columns: int = 6,
    tile: int = 256,
    camera: Camera | None = None,
) -> np.ndarray:
    """A labelled grid of renders, one per (label, weights) entry."""
    from PIL import Image, ImageDraw

    cam = camera or Camera(target=(0.0, -0.035, 0.06), distance=0.5, yaw_deg=18.0, pitch_deg=4.0)
    rows = (len(shapes) + columns - 1) // columns
    label_h = 22
    sheet = Image.new("RGB", (columns * tile, rows * (tile + label_h)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for i, (label, weights) in enumerate(shapes):
        img = render_template(template, weights, cam, (tile, tile))
        x, y = (i % columns) * tile, (i // columns) * (tile + label_h)
        sheet.paste(Image.fromarray(img), (x, y + label_h))
        draw.text((x + 6, y + 5), label, fill=(20, 20, 20))
    return np.asarray(sheet)


def save_png(image: np.ndarray, path: str | Path) -> None:
    from PIL import Image

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(path, optimize=True)


def write_docs_images(template: Template, out_dir: str | Path) -> list[Path]:
    """The neutral head from three sides and the blendshape sheet, as PNGs under ``out_dir``."""
    from PIL import Image

    out = Path(out_dir)
    views = [Camera(yaw_deg=0.0), Camera(yaw_deg=35.0, pitch_deg=5.0), Camera(yaw_deg=90.0)]
    tiles = [render_template(template, None, cam, (400, 480)) for cam in views]
    neutral = np.concatenate(tiles, axis=1)
    closeup = render_template(
        template, None, Camera(target=(0.0, -0.03, 0.07), distance=0.42, yaw_deg=22.0), (480, 480)
    )
    paths = [out / "head_neutral.png", out / "head_closeup.png", out / "head_blendshapes.png"]
    save_png(neutral, paths[0])
    save_png(closeup, paths[1])
    save_png(contact_sheet(template), paths[2])
    del Image
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Render the default head and its blendshape sheet to PNGs.")
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--template", type=Path, default=None, help="a template .npz (default: the built-in head)")
    args = parser.parse_args(argv)
    if args.template is not None:
        tpl = Template.load(args.template)
    else:
        from .default import default_template

        tpl = default_template()
    for path in write_docs_images(tpl, args.out):
        print(path)


if __name__ == "__main__":
    main()
