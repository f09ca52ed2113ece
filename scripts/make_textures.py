"""Generate the packaged tablecloth textures of the train and held-out visual pools.

    python scripts/make_textures.py [--seed 0] [--size 128]

Writes tap_core/sim/assets/textures/{train,held_out}/*.png and textures.json (seed, family,
parameters and sha256 of each file). The two pools come from different generator families
and colour ranges, so the held-out ones are clearly outside the training distribution:

- train (12): table-like materials in muted, warm or grey colours (saturation <= 0.45):
  wood grain, woven linen, speckled laminate.
- held_out (6): saturated cool or purple colours (saturation >= 0.6) in geometric patterns:
  stripes, polka dots, plaid.

Every file is a function of (--seed, --size): rerunning the script reproduces it bit for bit.
"""

from __future__ import annotations

import argparse
import colorsys
import hashlib
import json
from pathlib import Path

import numpy as np
from PIL import Image

OUT = Path(__file__).resolve().parents[1] / "tap_core" / "sim" / "assets" / "textures"
TRAIN_FAMILIES = ("wood", "linen", "speckle")
HELD_OUT_FAMILIES = ("stripes", "dots", "plaid")
PER_TRAIN_FAMILY, PER_HELD_OUT_FAMILY = 4, 2


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def _blend(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, W, 3) mix of colours a and b by weights t (H, W) in [0, 1]."""
    return a[None, None] * (1 - t[..., None]) + b[None, None] * t[..., None]


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Tileable value noise in [0, 1]: a cells x cells grid, bilinearly upsampled."""
    grid = rng.random((cells, cells))
    u = np.arange(size) * cells / size
    i0 = np.floor(u).astype(int)
    f = u - i0
    i1 = (i0 + 1) % cells
    rows = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]
    return rows[:, i0] * (1 - f)[None] + rows[:, i1] * f[None]


def wood(rng, size):
    """Wood grain: warm brown rings along one axis, bent by smooth noise."""
    base = _hsv(rng.uniform(0.05, 0.11), rng.uniform(0.3, 0.45), rng.uniform(0.55, 0.8))
    dark = base * rng.uniform(0.6, 0.75)
    y = np.arange(size)[:, None] / size
    bend = _smooth_noise(rng, size, 4) * rng.uniform(1.5, 3.0)
    t = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.integers(4, 9) * y + bend))
    return _blend(base, dark, t**2)


def linen(rng, size):
    """Woven linen: a fine warp-and-weft crosshatch in beige or grey."""
    base = _hsv(rng.uniform(0.08, 0.14), rng.uniform(0.05, 0.3), rng.uniform(0.6, 0.85))
    dark = base * 0.85
    x = np.arange(size)
    period = int(rng.integers(3, 6))
    weave = ((x[:, None] // period + x[None] // period) % 2).astype(float)
    t = 0.6 * weave + 0.4 * _smooth_noise(rng, size, 16)
    return _blend(base, dark, t)


def speckle(rng, size):
    """Speckled laminate: grey or sand with small darker and lighter flecks."""
    base = _hsv(rng.uniform(0.0, 0.15), rng.uniform(0.0, 0.25), rng.uniform(0.45, 0.75))
    img = np.repeat(base[None, None], size, 0).repeat(size, 1)
    flecks = rng.random((size, size))
    img[flecks < 0.06] *= 0.7
    img[flecks > 0.95] = np.minimum(1.0, img[flecks > 0.95] * 1.25)
    return img


def stripes(rng, size):
    """Bold stripes of two saturated cool colours."""
    hue = rng.uniform(0.5, 0.85)
    a, b = _hsv(hue, rng.uniform(0.7, 0.95), 0.85), _hsv(hue + 0.12, 0.9, 0.55)
    x = np.arange(size)
    t = ((x[None] + x[:, None] * rng.integers(0, 2)) // int(rng.integers(8, 17)) % 2)
    return _blend(a, b, np.broadcast_to(t, (size, size)).astype(float))


def dots(rng, size):
    """Polka dots of one saturated colour on another."""
    hue = rng.uniform(0.45, 0.9)
    ground, dot = _hsv(hue, 0.85, 0.7), _hsv(hue + 0.35, 0.7, 0.95)
    period = int(rng.integers(12, 22))
    x = (np.arange(size) % period) - period / 2
    r2 = x[:, None] ** 2 + x[None] ** 2
    return _blend(ground, dot, (r2 < (period * 0.3) ** 2).astype(float))


def plaid(rng, size):
    """Tartan plaid: crossing bands of saturated colour over a saturated ground."""
    hue = rng.uniform(0.5, 0.8)
    ground, band = _hsv(hue, 0.8, 0.6), _hsv(hue - 0.1, 0.95, 0.85)
    x = np.arange(size)
    period = int(rng.integers(16, 33))
    on = ((x % period) < period // 3).astype(float)
    t = np.clip(0.6 * on[:, None] + 0.6 * on[None], 0, 1)
    return _blend(ground, band, t)


GENERATORS = {f.__name__: f for f in (wood, linen, speckle, stripes, dots, plaid)}


def make(seed: int, size: int) -> list[dict]:
    """Write every texture and return its manifest rows."""
    rows = []
    plan = [("train", f, PER_TRAIN_FAMILY) for f in TRAIN_FAMILIES]
    plan += [("held_out", f, PER_HELD_OUT_FAMILY) for f in HELD_OUT_FAMILIES]
    for k, (pool, family, count) in enumerate(plan):
        (OUT / pool).mkdir(parents=True, exist_ok=True)
        for i in range(count):
            rng = np.random.default_rng([seed, k, i])
            img = np.clip(GENERATORS[family](rng, size), 0.0, 1.0)
            path = OUT / pool / f"{family}_{i:02d}.png"
            Image.fromarray(np.rint(img * 255).astype(np.uint8)).save(path, optimize=True)
            rows.append({"pool": pool, "name": f"{pool}/{family}_{i:02d}", "family": family,
                         "file": f"{pool}/{path.name}", "bytes": path.stat().st_size,
                         "sha256": hashlib.sha256(path.read_bytes()).hexdigest()})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=128)
    args = parser.parse_args()
    rows = make(args.seed, args.size)
    manifest = {"seed": args.seed, "size": args.size, "script": "scripts/make_textures.py",
                "textures": rows}
    (OUT / "textures.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"{len(rows)} textures, {sum(r['bytes'] for r in rows) / 1024:.0f} KB, under {OUT}")


if __name__ == "__main__":
    main()
