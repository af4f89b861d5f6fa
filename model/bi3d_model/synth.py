"""Synthetic rectified stereo with exact ground truth, generated on the fly from a seed.

A scene is a stack of textured surfaces (fronto-parallel planes, slanted planes, curved patches) in
front of a background (a far wall, often with a slanted ground plane). Each surface is described in
left-view coordinates by a shape (a star-shaped blob, convex polygon or ellipse, evaluated analytically at
any sub-pixel position), a disparity field d(x, y) = c + a x' + b y' + q (x'^2 + y'^2) (an affine field is
exactly a 3D plane for rectified cameras) and a texture mapping.

Both views are rendered by z-buffering, so the right view is a true second camera: the right pixel x_r
sees, of all surfaces whose left position x_l = x_r + d(x_l, y) is inside their shape, the one with the
largest disparity (closest). Occlusions and disocclusions fall out of that. Textures come from
procedural generators and from natural images shipped inside scikit-image (no downloads). Photometric
differences between the views (gain, gamma, noise, blur) are applied last; ground truth is the left
view's disparity of the winning surface.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_SKIMAGE_TEXTURES = (
    "astronaut.png",
    "brick.png",
    "camera.png",
    "cell.png",
    "chelsea.png",
    "coffee.png",
    "coins.png",
    "color.png",
    "grass.png",
    "gravel.png",
    "horse.png",
    "hubble_deep_field.jpg",
    "ihc.png",
    "moon.png",
    "page.png",
    "retina.jpg",
    "rocket.jpg",
    "text.png",
    "microaneurysms.png",
    # not motorcycle_left.png: it is a frame of the Middlebury 2014 stereo benchmark, and no real stereo
    # frame but the dev pairs may reach training or selection (the data rule, README model card)
)


@functools.lru_cache(maxsize=1)
def natural_textures() -> tuple[np.ndarray, ...]:
    """Natural images bundled with scikit-image, as float32 RGB in [0,1], at most 512 px on a side."""
    from PIL import Image
    import skimage

    root = Path(skimage.__file__).parent / "data"
    out = []
    for name in _SKIMAGE_TEXTURES:
        path = root / name
        if not path.exists():
            continue
        img = Image.open(path).convert("RGB")
        scale = 512 / max(img.size)
        if scale < 1:
            img = img.resize((max(8, int(img.size[0] * scale)), max(8, int(img.size[1] * scale))), Image.BILINEAR)
        out.append(np.asarray(img, np.float32) / 255.0)
    if not out:
        raise RuntimeError("no scikit-image sample images found; install scikit-image")
    return tuple(out)


def _value_noise(rng: np.random.Generator, h: int, w: int, octaves: int) -> np.ndarray:
    """Multi-octave value noise in [0,1], [h,w]."""
    from PIL import Image

    acc = np.zeros((h, w), np.float32)
    amp_total = 0.0
    amp = 1.0
    cells = int(rng.integers(2, 6))
    for _ in range(octaves):
        gh, gw = max(2, h * cells // 64 + 2), max(2, w * cells // 64 + 2)
        grid = rng.random((gh, gw)).astype(np.float32)
        up = np.asarray(Image.fromarray(grid).resize((w, h), Image.BICUBIC), np.float32)
        acc += amp * up
        amp_total += amp
        amp *= float(rng.uniform(0.4, 0.7))
        cells *= 2
    acc /= amp_total
    lo, hi = np.percentile(acc, [1, 99])
    return np.clip((acc - lo) / max(hi - lo, 1e-6), 0, 1)


def procedural_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """One of: coloured multi-octave noise, stripes, checkers, dots, or noise-modulated mixes. [size,size,3]."""
    kind = int(rng.integers(0, 5))
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    if kind == 0:
        chans = [_value_noise(rng, size, size, int(rng.integers(3, 7))) for _ in range(3)]
        tex = np.stack(chans, -1)
        mix = rng.uniform(0.0, 0.8)
        gray = tex.mean(-1, keepdims=True)
        tex = mix * gray + (1 - mix) * tex
    elif kind == 1:
        theta = rng.uniform(0, math.pi)
        freq = rng.uniform(0.05, 0.5)
        phase = xx * math.cos(theta) + yy * math.sin(theta)
        base = 0.5 + 0.5 * np.sin(phase * freq + 3 * _value_noise(rng, size, size, 3))
        tex = base[..., None] * rng.uniform(0.3, 1.0, 3) + (1 - base[..., None]) * rng.uniform(0.0, 0.7, 3)
    elif kind == 2:
        period = float(rng.uniform(6, 40))
        ch = ((np.floor(xx / period) + np.floor(yy / period)) % 2).astype(np.float32)
        ch = 0.7 * ch + 0.3 * _value_noise(rng, size, size, 4)
        tex = ch[..., None] * rng.uniform(0.4, 1.0, 3) + (1 - ch[..., None]) * rng.uniform(0.0, 0.5, 3)
    elif kind == 3:
        tex = np.ones((size, size, 3), np.float32) * rng.uniform(0.2, 0.8, 3)
        n = int(rng.integers(40, 200))
        for _ in range(n):
            cy, cx = rng.uniform(0, size, 2)
            r = rng.uniform(2, 14)
            m = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
            tex[m] = rng.uniform(0, 1, 3)
        tex = 0.8 * tex + 0.2 * _value_noise(rng, size, size, 5)[..., None]
    else:
        a = _value_noise(rng, size, size, 6)
        b = _value_noise(rng, size, size, 2)
        tex = np.stack([a, 0.5 * (a + b), b], -1)[..., rng.permutation(3)]
    return np.clip(tex, 0, 1).astype(np.float32)


@functools.lru_cache(maxsize=4)
def procedural_bank(count: int = 96, size: int = 192, seed: int = 20200614) -> tuple[np.ndarray, ...]:
    """A fixed bank of procedural textures (built once per process); scenes pick, recolour and warp them."""
    rng = np.random.default_rng(seed)
    return tuple(procedural_texture(rng, size) for _ in range(count))


@dataclass
class Surface:
    kind: str  # "blob", "polygon", "ellipse", "background"
    cx: float
    cy: float
    # shape
    radius: float
    harmonics: np.ndarray  # [K,2] amplitude, phase for the blob radius
    poly: np.ndarray  # [M,3] half-planes n.x <= c (polygon)
    axes: tuple[float, float, float]  # ellipse a, b, angle
    # disparity field
    c: float
    a: float
    b: float
    q: float
    # texture
    texture: np.ndarray
    tex_affine: np.ndarray  # [2,3] (x,y,1) -> (u,v) in texture pixels
    shade: tuple[float, float, float]  # multiplicative shading gradient

    def disparity(self, x: np.ndarray, y: np.ndarray, max_disparity: float) -> np.ndarray:
        dx, dy = x - self.cx, y - self.cy
        d = self.c + self.a * dx + self.b * dy + self.q * (dx * dx + dy * dy)
        return np.clip(d, 0.0, max_disparity)

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if self.kind == "background":
            return np.ones(np.broadcast(x, y).shape, bool)
        dx, dy = x - self.cx, y - self.cy
        if self.kind == "blob":
            theta = np.arctan2(dy, dx)
            r = np.full_like(theta, self.radius)
            for k, (amp, ph) in enumerate(self.harmonics, start=2):
                r = r + self.radius * amp * np.cos(k * theta + ph)
            return dx * dx + dy * dy < r * r
        if self.kind == "ellipse":
            ea, eb, ang = self.axes
            ca, sa = math.cos(ang), math.sin(ang)
            u = (ca * dx + sa * dy) / ea
            v = (-sa * dx + ca * dy) / eb
            return u * u + v * v < 1
        m = np.ones(np.broadcast(x, y).shape, bool)
        if len(self.poly) >= 3:  # object polygons stay bounded even when their normals leave a gap
            m &= dx * dx + dy * dy < (1.6 * self.radius) ** 2
        for nx, ny, cc in self.poly:
            m &= nx * dx + ny * dy <= cc
        return m

    def color(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        t = self.texture
        th, tw = t.shape[:2]
        u = self.tex_affine[0, 0] * x + self.tex_affine[0, 1] * y + self.tex_affine[0, 2]
        v = self.tex_affine[1, 0] * x + self.tex_affine[1, 1] * y + self.tex_affine[1, 2]
        # mirrored tiling keeps natural images continuous across their borders
        u = np.abs(((u / (tw - 1)) + 1) % 2 - 1) * (tw - 1)
        v = np.abs(((v / (th - 1)) + 1) % 2 - 1) * (th - 1)
        u0 = np.clip(np.floor(u).astype(np.int64), 0, tw - 2)
        v0 = np.clip(np.floor(v).astype(np.int64), 0, th - 2)
        fu = (u - u0)[..., None].astype(np.float32)
        fv = (v - v0)[..., None].astype(np.float32)
        c00 = t[v0, u0]
        c01 = t[v0, u0 + 1]
        c10 = t[v0 + 1, u0]
        c11 = t[v0 + 1, u0 + 1]
        col = (c00 * (1 - fu) + c01 * fu) * (1 - fv) + (c10 * (1 - fu) + c11 * fu) * fv
        s0, sx, sy = self.shade
        shade = s0 + sx * (x - self.cx) + sy * (y - self.cy)
        return col * np.clip(shade, 0.3, 1.5)[..., None].astype(np.float32)


class SceneGenerator:
    """Seeded generator of (left, right, disparity) at a given size.

    `sample(seed)` is a pure function of the seed, so a held-out set is just a range of seeds.
    """

    def __init__(
        self,
        height: int,
        width: int,
        max_disparity: float = 192.0,
        surfaces: tuple[int, int] = (4, 14),
        photometric: bool = True,
        natural_fraction: float = 0.5,
        low_contrast: float = 0.0,
    ) -> None:
        self.height = height
        self.width = width
        self.max_disparity = float(max_disparity)
        self.surfaces = surfaces
        self.photometric = photometric
        self.natural_fraction = natural_fraction
        # share of surfaces whose texture contrast is cut to 5-40 % (plain walls, boxes, painted panels)
        self.low_contrast = low_contrast

    # -- scene -------------------------------------------------------------------------------------------
    def _disparity_level(self, rng: np.random.Generator, far: float, near: float) -> float:
        """Mixture: log-uniform (lots of small disparities, as in real scenes) and uniform (near content)."""
        lo, hi = max(far, 0.5), max(near, far + 1.0)
        if rng.random() < 0.6:
            return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        return float(rng.uniform(lo, hi))

    def _texture(self, rng: np.random.Generator, scale: float) -> tuple[np.ndarray, np.ndarray]:
        if rng.random() < self.natural_fraction:
            pool = natural_textures()
            tex = pool[int(rng.integers(0, len(pool)))]
            if rng.random() < 0.3:
                tex = np.ascontiguousarray(tex[:, ::-1])
            if rng.random() < 0.3:
                tex = np.ascontiguousarray(tex[..., rng.permutation(3)])
        else:
            bank = procedural_bank()
            tex = bank[int(rng.integers(0, len(bank)))]
            if rng.random() < 0.5:
                tex = np.ascontiguousarray(tex[..., rng.permutation(3)])
            if rng.random() < 0.2:
                tex = 1.0 - tex
        ang = rng.uniform(-math.pi, math.pi)
        s = scale * float(math.exp(rng.uniform(-0.7, 0.7)))
        aff = np.array(
            [
                [s * math.cos(ang), -s * math.sin(ang) * rng.uniform(0.8, 1.2), rng.uniform(0, tex.shape[1])],
                [s * math.sin(ang), s * math.cos(ang), rng.uniform(0, tex.shape[0])],
            ]
        )
        return tex, aff

    def _surface(self, rng: np.random.Generator, kind: str, d_far: float, d_near: float) -> Surface:
        h, w = self.height, self.width
        size = min(h, w)
        c = self._disparity_level(rng, d_far, d_near)
        cx = rng.uniform(-0.1 * w, 1.1 * w) + c * 0.5  # bias right so surfaces stay visible in both views
        cy = rng.uniform(-0.1 * h, 1.1 * h)
        radius = size * float(math.exp(rng.uniform(math.log(0.06), math.log(0.45))))
        slant = rng.random()
        # keep |dd/dx| < 0.4 so the right-view inversion is well posed; most surfaces fronto-parallel or mild
        lim = 0.0 if slant < 0.35 else (0.08 if slant < 0.8 else 0.3)
        a = float(rng.uniform(-lim, lim))
        b = float(rng.uniform(-lim, lim))
        q = 0.0
        if rng.random() < 0.2:
            q = float(rng.uniform(-1, 1) * 0.15 / max(radius, 1.0))
        harmonics = np.stack([rng.uniform(0, 0.25, 4) / np.arange(1, 5), rng.uniform(0, 2 * math.pi, 4)], 1)
        m = int(rng.integers(3, 8))
        angles = np.sort(rng.uniform(0, 2 * math.pi, m))
        poly = np.stack([np.cos(angles), np.sin(angles), radius * rng.uniform(0.5, 1.0, m)], 1)
        axes = (radius * rng.uniform(0.5, 1.3), radius * rng.uniform(0.3, 1.0), rng.uniform(0, math.pi))
        tex, aff = self._texture(rng, float(rng.uniform(0.5, 2.0)))
        if self.low_contrast and rng.random() < self.low_contrast:  # no draw at 0: older streams unchanged
            alpha = float(math.exp(rng.uniform(math.log(0.05), math.log(0.4))))
            mean = tex.mean(axis=(0, 1), keepdims=True)
            tex = (mean + alpha * (tex - mean)).astype(np.float32)
        shade = (float(rng.uniform(0.7, 1.1)), float(rng.normal(0, 0.3 / size)), float(rng.normal(0, 0.3 / size)))
        return Surface(kind, cx, cy, radius, harmonics, poly, axes, c, a, b, q, tex, aff, shade)

    def scene(self, rng: np.random.Generator) -> list[Surface]:
        h, w = self.height, self.width
        md = self.max_disparity
        # Per scene, a random disparity band so some scenes are all-far (KITTI/Middlebury-like) and some deep.
        near = md * float(rng.choice([0.1, 0.2, 0.4, 0.7, 1.0], p=[0.2, 0.2, 0.2, 0.2, 0.2]))
        far = float(rng.uniform(0, min(0.3 * near, 10.0)))
        bg = self._surface(rng, "background", far, far + 1.0)
        bg.cx, bg.cy = w / 2, h / 2
        bg.c = far
        bg.a = float(rng.uniform(-0.02, 0.02))
        bg.b = float(rng.uniform(-0.02, 0.02))
        bg.q = 0.0
        surfaces = [bg]
        if rng.random() < 0.5:
            # slanted ground plane: disparity grows linearly below a horizon line
            g = self._surface(rng, "polygon", far, near)
            horizon = rng.uniform(0.3, 0.7) * h
            g.cx, g.cy = w / 2, horizon
            g.poly = np.array([[0.0, -1.0, 0.0]])  # y >= horizon
            g.c = far
            g.a = 0.0
            g.b = float(rng.uniform(0.2, 1.0) * max(near - far, 1.0) / max(h - horizon, 1.0))
            g.b = min(g.b, 0.9)
            g.q = 0.0
            surfaces.append(g)
        n = int(rng.integers(self.surfaces[0], self.surfaces[1] + 1))
        for _ in range(n):
            kind = str(rng.choice(["blob", "polygon", "ellipse"]))
            surfaces.append(self._surface(rng, kind, far, near))
        return surfaces

    # -- rendering ---------------------------------------------------------------------------------------
    def _window(self, s: Surface, view: str) -> tuple[int, int, int, int]:
        """Pixel window [y0,y1) x [x0,x1) outside of which surface `s` cannot appear in `view`."""
        h, w = self.height, self.width
        if s.kind == "background" or (s.kind == "polygon" and len(s.poly) < 3):
            return 0, h, 0, w
        r = 1.6 * s.radius
        y0, y1 = s.cy - r, s.cy + r
        x0, x1 = s.cx - r, s.cx + r
        if view == "right":
            xs = np.array([x0, x1, x0, x1, s.cx], np.float32)
            ys = np.array([y0, y0, y1, y1, s.cy], np.float32)
            d = s.disparity(xs, ys, self.max_disparity)
            slack = abs(s.q) * r * r
            x0, x1 = x0 - float(d.max()) - slack, x1 - float(d.min()) + slack
        yi0, yi1 = max(0, int(math.floor(y0))), min(h, int(math.ceil(y1)) + 1)
        xi0, xi1 = max(0, int(math.floor(x0))), min(w, int(math.ceil(x1)) + 1)
        return yi0, max(yi0, yi1), xi0, max(xi0, xi1)

    def render(self, surfaces: list[Surface]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """-> left [H,W,3], right [H,W,3], left disparity [H,W], right disparity [H,W] (before photometrics)."""
        h, w = self.height, self.width
        md = self.max_disparity
        views = []
        for view in ("left", "right"):
            best = np.full((h, w), -1.0, np.float32)
            owner = np.full((h, w), -1, np.int64)
            xl_best = np.zeros((h, w), np.float32)
            for i, s in enumerate(surfaces):
                y0, y1, x0, x1 = self._window(s, view)
                if y1 <= y0 or x1 <= x0:
                    continue
                yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
                if view == "left":
                    xl = xx
                else:
                    xl = xx + s.disparity(xx, yy, md)
                    for _ in range(4):  # fixed point of x_l = x_r + d(x_l, y)
                        xl = xx + s.disparity(xl, yy, md)
                d = s.disparity(xl, yy, md).astype(np.float32)
                win = best[y0:y1, x0:x1]
                hit = s.inside(xl, yy) & (d > win)
                win[hit] = d[hit]
                owner[y0:y1, x0:x1][hit] = i
                xl_best[y0:y1, x0:x1][hit] = xl[hit]
            img = np.zeros((h, w, 3), np.float32)
            ys, xs = np.mgrid[0:h, 0:w]
            for i, s in enumerate(surfaces):
                m = owner == i
                if m.any():
                    img[m] = s.color(xl_best[m].astype(np.float64), ys[m].astype(np.float64))
            views.append((np.clip(img, 0, 1), best))
        (left, disp_l), (right, disp_r) = views
        return left, right, disp_l, disp_r

    def _photometric(self, rng: np.random.Generator, img: np.ndarray, shared: dict) -> np.ndarray:
        from PIL import Image, ImageFilter

        x = img
        if shared["gray"]:
            x = np.repeat(x.mean(-1, keepdims=True), 3, -1)
        gain = shared["gain"] * rng.uniform(0.9, 1.1, 3)
        x = x * gain + shared["bias"] + rng.uniform(-0.03, 0.03)
        x = np.clip(x, 0, 1) ** (shared["gamma"] * rng.uniform(0.93, 1.07))
        sigma = shared["blur"] * rng.uniform(0.7, 1.3)
        if sigma > 0.2:
            pil = Image.fromarray((np.clip(x, 0, 1) * 255).astype(np.uint8))
            x = np.asarray(pil.filter(ImageFilter.GaussianBlur(sigma)), np.float32) / 255.0
        x = x + rng.normal(0, shared["noise"] * rng.uniform(0.7, 1.3), x.shape)
        # 8-bit quantization as a camera would deliver
        return (np.round(np.clip(x, 0, 1) * 255) / 255).astype(np.float32)

    def sample(self, seed: int) -> dict[str, np.ndarray]:
        rng = np.random.default_rng(seed)
        surfaces = self.scene(rng)
        left, right, disp, disp_right = self.render(surfaces)
        if self.photometric:
            shared = {
                "gray": rng.random() < 0.1,
                "gain": rng.uniform(0.6, 1.3),
                "bias": rng.uniform(-0.1, 0.1),
                "gamma": float(math.exp(rng.uniform(-0.35, 0.35))),
                "blur": float(rng.choice([0.0, rng.uniform(0.3, 1.2)], p=[0.5, 0.5])),
                "noise": float(rng.uniform(0.0, 0.03)),
            }
            left = self._photometric(rng, left, shared)
            right = self._photometric(rng, right, shared)
        return {"left": left, "right": right, "disparity": disp, "disparity_right": disp_right}


def occlusion_mask(disp_left: np.ndarray, disp_right: np.ndarray, tol: float = 0.5) -> np.ndarray:
    """True where the left pixel is visible in the right view (left-right consistency of the rendered GT)."""
    h, w = disp_left.shape
    xx = np.arange(w)[None, :].repeat(h, 0)
    xr = np.round(xx - disp_left).astype(np.int64)
    inside = (xr >= 0) & (xr < w)
    xr_c = np.clip(xr, 0, w - 1)
    dr = np.take_along_axis(disp_right, xr_c, axis=1)
    return inside & (np.abs(dr - disp_left) < tol)
