"""Procedural textures for the synthetic world.

Every texture is an RGB ``uint8`` image of shape ``(H, W, 3)`` drawn from an explicit
``numpy.random.Generator``, so a seed gives the same pixels. Textures are made for SIFT:
multi-scale value noise everywhere (no flat areas) plus random marks at many sizes (shapes,
pseudo-text, posters, tiles, wood grain), never a repeated tile. Sizes are given in texels;
``ppm`` (texels per metre) tells a generator how large a centimetre is, so marks keep their
physical size whatever the resolution.
"""

from __future__ import annotations

import string

import cv2
import numpy as np

_LETTERS = string.ascii_uppercase + string.digits
_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX)


def value_noise(
    rng: np.random.Generator, height: int, width: int, cell_sizes: tuple[float, ...], channels: int
) -> np.ndarray:
    """Sum of bicubically interpolated random grids, one per cell size, normalised.

    Args:
        rng: random source.
        height: output height in texels.
        width: output width in texels.
        cell_sizes: grid spacings in texels (one octave each); larger cells get larger
            amplitude (amplitude proportional to ``sqrt(cell)``).
        channels: number of channels.

    Returns:
        Noise of shape ``(height, width, channels)``, float32, zero mean and unit standard
        deviation per channel.
    """
    out = np.zeros((height, width, channels), np.float32)
    for cell in cell_sizes:
        cell = max(float(cell), 1.0)
        gh, gw = int(np.ceil(height / cell)) + 3, int(np.ceil(width / cell)) + 3
        grid = rng.standard_normal((gh, gw, channels)).astype(np.float32)
        big = cv2.resize(
            grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC
        ).reshape(int(gh * cell), int(gw * cell), channels)
        oy = int(rng.integers(0, max(1, big.shape[0] - height - int(cell)) + 1))
        ox = int(rng.integers(0, max(1, big.shape[1] - width - int(cell)) + 1))
        out += np.sqrt(cell) * big[oy : oy + height, ox : ox + width]
    out -= out.mean(axis=(0, 1), keepdims=True)
    out /= out.std(axis=(0, 1), keepdims=True) + 1e-6
    return out


def _octaves(ppm: float, smallest_m: float, largest_m: float) -> tuple[float, ...]:
    """Cell sizes in texels from ``smallest_m`` to ``largest_m`` metres, doubling."""
    cells = []
    c = max(smallest_m * ppm, 2.0)
    while c <= largest_m * ppm:
        cells.append(c)
        c *= 2.0
    return tuple(cells) or (2.0,)


def random_colour(
    rng: np.random.Generator, saturation: float = 0.6, value: float = 0.7
) -> np.ndarray:
    """An RGB colour (float32 in [0, 1], shape ``(3,)``) with a random hue."""
    hsv = np.array([[[rng.uniform(0, 180), saturation * 255, value * 255]]], np.float32)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return rgb.astype(np.float32) / 255.0


def tint(colour: np.ndarray, hue_shift_deg: float, value_scale: float = 1.0) -> np.ndarray:
    """Rotate the hue of an RGB colour (float in [0, 1], shape ``(3,)``) and scale its value."""
    px = (np.clip(colour, 0, 1) * 255).astype(np.uint8).reshape(1, 1, 3)
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + hue_shift_deg / 2.0) % 180.0
    hsv[..., 2] = np.clip(hsv[..., 2] * value_scale, 0, 255)
    rgb = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0]
    return rgb.astype(np.float32) / 255.0


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _base(
    rng: np.random.Generator,
    h: int,
    w: int,
    ppm: float,
    colour: np.ndarray,
    amplitude: float,
    smallest_m: float = 0.01,
    largest_m: float = 1.0,
) -> np.ndarray:
    """A colour with multi-scale noise: luminance noise plus weaker chroma noise."""
    cells = _octaves(ppm, smallest_m, largest_m)
    lum = value_noise(rng, h, w, cells, 1)
    chroma = value_noise(rng, h, w, cells[len(cells) // 2 :] or cells, 3)
    img = colour[None, None, :] * (1.0 + amplitude * lum) + 0.1 * amplitude * chroma
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def _colour_tuple(c: np.ndarray) -> tuple[float, float, float]:
    c = np.clip(c, 0, 1)
    return (float(c[0]), float(c[1]), float(c[2]))


def draw_marks(
    rng: np.random.Generator,
    img: np.ndarray,
    ppm: float,
    density: float,
    max_size_m: float = 0.15,
    colourful: float = 0.3,
) -> None:
    """Draw random small marks in place: discs, rings, rectangles, strokes and pseudo-text.

    Args:
        rng: random source.
        img: float32 image ``(H, W, 3)`` in [0, 1], modified in place.
        ppm: texels per metre.
        density: marks per square metre.
        max_size_m: the largest mark size in metres (sizes are log-uniform from 1 cm).
        colourful: share of marks in a random colour (the others are a darker shade of the
            background).
    """
    h, w = img.shape[:2]
    n = int(rng.poisson(density * (h / ppm) * (w / ppm)))
    for _ in range(n):
        size = float(np.exp(rng.uniform(np.log(0.01), np.log(max_size_m)))) * ppm
        cx, cy = int(rng.integers(0, w)), int(rng.integers(0, h))
        base = img[min(cy, h - 1), min(cx, w - 1)]
        if rng.random() >= colourful:
            colour = np.clip(base * rng.uniform(0.2, 0.7), 0, 1)  # darker than the background
        else:
            colour = random_colour(rng, rng.uniform(0.2, 0.7), rng.uniform(0.3, 0.9))
        col = _colour_tuple(colour)
        thick = max(1, int(round(size * rng.uniform(0.05, 0.2))))
        r = max(1, int(size / 2))
        kind = rng.integers(0, 6)
        if kind == 0:
            cv2.circle(img, (cx, cy), r, col, -1, cv2.LINE_AA)
        elif kind == 1:
            cv2.circle(img, (cx, cy), r, col, thick, cv2.LINE_AA)
        elif kind == 2:
            ax = (r, max(1, int(r * rng.uniform(0.3, 1.0))))
            cv2.ellipse(img, (cx, cy), ax, rng.uniform(0, 180), 0, 360, col, -1, cv2.LINE_AA)
        elif kind == 3:
            pts = rng.normal(0, r, (int(rng.integers(3, 6)), 2)) + [cx, cy]
            cv2.fillPoly(img, [pts.astype(np.int32)], col, cv2.LINE_AA)
        elif kind == 4:
            pts = np.cumsum(rng.normal(0, r / 2, (int(rng.integers(2, 5)), 2)), axis=0) + [cx, cy]
            cv2.polylines(img, [pts.astype(np.int32)], False, col, thick, cv2.LINE_AA)
        else:
            _text(rng, img, (cx, cy), size, col)


def _text(
    rng: np.random.Generator,
    img: np.ndarray,
    org: tuple[int, int],
    height_px: float,
    colour: tuple[float, float, float],
) -> None:
    """Random letters of about ``height_px`` texels at ``org`` (bottom-left), blended into
    the float image through an 8-bit coverage mask (OpenCV draws text on 8-bit images only)."""
    word = "".join(rng.choice(list(_LETTERS), int(rng.integers(2, 8))))
    scale = max(height_px / 22.0, 0.15)
    thick = max(1, int(round(scale * rng.uniform(1.0, 2.5))))
    font = _FONTS[int(rng.integers(0, len(_FONTS)))]
    (tw, th), base = cv2.getTextSize(word, font, scale, thick)
    pad = thick + 1
    mask = np.zeros((th + base + 2 * pad, tw + 2 * pad), np.uint8)
    cv2.putText(mask, word, (pad, pad + th), font, scale, 255, thick, cv2.LINE_AA)
    x, y = org[0] - pad, org[1] - th - pad
    h, w = img.shape[:2]
    x0, y0 = max(x, 0), max(y, 0)
    x1, y1 = min(x + mask.shape[1], w), min(y + mask.shape[0], h)
    if x1 <= x0 or y1 <= y0:
        return
    alpha = mask[y0 - y : y1 - y, x0 - x : x1 - x, None].astype(np.float32) / 255.0
    region = img[y0:y1, x0:x1]
    region *= 1.0 - alpha
    region += alpha * np.asarray(colour, np.float32)


def _poster(rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    """A framed picture: bright noise, big shapes and a title line."""
    pal = [random_colour(rng, rng.uniform(0.4, 1.0), rng.uniform(0.5, 1.0)) for _ in range(3)]
    img = _base(rng, h, w, ppm, pal[0], 0.5, 0.005, 0.3)
    for _ in range(int(rng.integers(3, 9))):
        c = _colour_tuple(pal[int(rng.integers(0, 3))] * rng.uniform(0.3, 1.0))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.uniform(0.05, 0.35) * min(h, w)) + 1
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), r, c, -1, cv2.LINE_AA)
        else:
            cv2.rectangle(img, (x - r, y - r // 2), (x + r, y + r // 2), c, -1, cv2.LINE_AA)
    draw_marks(rng, img, ppm, density=400.0, max_size_m=0.06)
    for _ in range(int(rng.integers(1, 4))):
        org = (int(rng.integers(0, max(1, w // 2))), int(rng.integers(h // 4, h)))
        _text(rng, img, org, rng.uniform(0.04, 0.1) * ppm, _colour_tuple(pal[2] * 0.3))
    frame = max(2, int(0.015 * ppm))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), _colour_tuple(pal[1] * 0.25), frame)
    return img


def _paste(dst: np.ndarray, src: np.ndarray, x: int, y: int) -> None:
    """Paste ``src`` into ``dst`` at top-left ``(x, y)``, clipped to ``dst``."""
    h, w = dst.shape[:2]
    sh, sw = src.shape[:2]
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + sw, w), min(y + sh, h)
    if x1 > x0 and y1 > y0:
        dst[y0:y1, x0:x1] = src[y0 - y : y1 - y, x0 - x : x1 - x]


def wall_texture(rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    """Painted plaster with posters, pinned notes, stains and scribbles.

    Args:
        rng: random source.
        h: height in texels (row 0 is the top of the wall).
        w: width in texels.
        ppm: texels per metre.

    Returns:
        ``(h, w, 3)`` uint8.
    """
    paint = random_colour(rng, rng.uniform(0.05, 0.35), rng.uniform(0.55, 0.85))
    img = _base(rng, h, w, ppm, paint, 0.14, 0.005, 1.5)
    draw_marks(rng, img, ppm, density=30.0, max_size_m=0.2, colourful=0.25)
    wall_m = w / ppm
    for _ in range(int(rng.poisson(wall_m / 1.1)) + 1):
        ph = int(rng.uniform(0.25, 0.9) * ppm)
        pw = int(ph * rng.uniform(0.6, 1.6))
        x = int(rng.integers(-pw // 4, max(1, w - pw // 2)))
        y = int(rng.uniform(0.3, 1.5) * ppm)
        _paste(img, _poster(rng, ph, pw, ppm), x, y)
    for _ in range(int(rng.poisson(wall_m * 1.5))):
        nh = int(rng.uniform(0.06, 0.15) * ppm)
        note = _base(rng, nh, nh, ppm, random_colour(rng, 0.5, 0.95), 0.1, 0.005, 0.1)
        for k in range(int(rng.integers(1, 4))):
            _text(rng, note, (2, int((k + 1) * nh / 4)), nh / 5, (0.1, 0.1, 0.2))
        _paste(img, note, int(rng.integers(0, w)), int(rng.integers(0, h)))
    skirting = int(0.08 * ppm)
    img[h - skirting :] *= 0.55
    return _to_uint8(img)


def floor_texture(rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    """Tiles or wooden planks with wear, dirt and scattered marks."""
    if rng.random() < 0.5:
        img = wood(rng, h, w, ppm, along_rows=rng.random() < 0.5)
    else:
        img = _tiles(rng, h, w, ppm)
    draw_marks(rng, img, ppm, density=20.0, max_size_m=0.12, colourful=0.05)
    return _to_uint8(img)


def _tiles(rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    tile = int(rng.uniform(0.25, 0.6) * ppm)
    base = random_colour(rng, rng.uniform(0.05, 0.4), rng.uniform(0.45, 0.8))
    img = _base(rng, h, w, ppm, base, 0.22, 0.004, 2.0)
    rows, cols = h // tile + 2, w // tile + 2
    jitter = rng.uniform(0.75, 1.25, (rows, cols, 1)).astype(np.float32)
    if rng.random() < 0.4:  # checker of two colours
        other = random_colour(rng, 0.3, 0.5) / np.maximum(base, 0.05)
        mask = (np.add.outer(np.arange(rows), np.arange(cols)) % 2 == 1)[..., None]
        jitter = np.where(mask, jitter * other[None, None], jitter)
    per_texel = cv2.resize(jitter, (cols * tile, rows * tile), interpolation=cv2.INTER_NEAREST)
    img *= per_texel.reshape(rows * tile, cols * tile, -1)[:h, :w]
    grout = max(1, int(0.006 * ppm))
    dark = _colour_tuple(base * 0.35)
    for k in range(0, w, tile):
        cv2.line(img, (k, 0), (k, h - 1), dark, grout)
    for k in range(0, h, tile):
        cv2.line(img, (0, k), (w - 1, k), dark, grout)
    return np.clip(img, 0, 1)


def wood(rng: np.random.Generator, h: int, w: int, ppm: float, along_rows: bool) -> np.ndarray:
    """Wood grain in boards of random widths (float32 ``(h, w, 3)`` in [0, 1])."""
    hh, ww = (h, w) if along_rows else (w, h)
    colour = np.array([rng.uniform(0.45, 0.75), rng.uniform(0.3, 0.5), rng.uniform(0.15, 0.3)])
    colour = (colour * rng.uniform(0.6, 1.2)).astype(np.float32)
    img = np.empty((hh, ww, 3), np.float32)
    y = 0
    warp = value_noise(rng, hh, ww, _octaves(ppm, 0.02, 0.5), 1)[..., 0]
    fine = value_noise(rng, hh, ww, _octaves(ppm, 0.002, 0.02), 1)[..., 0]
    xs = np.arange(ww, dtype=np.float32)[None, :]
    while y < hh:
        bw = int(rng.uniform(0.08, 0.2) * ppm) + 2
        rows = slice(y, min(y + bw, hh))
        freq = rng.uniform(25, 70) / ppm
        phase = rng.uniform(0, 2 * np.pi)
        yy = np.arange(rows.start, rows.stop, dtype=np.float32)[:, None]
        grain = np.sin(
            freq * (yy * rng.uniform(2, 6) + 0.05 * xs + 6.0 * warp[rows]) * 2 * np.pi / 10 + phase
        )
        shade = rng.uniform(0.75, 1.2)
        lum = shade * (1.0 + 0.18 * grain + 0.12 * fine[rows])
        img[rows] = colour[None, None] * lum[..., None]
        img[rows.start : rows.start + max(1, int(0.004 * ppm))] *= 0.4
        y += bw
    for _ in range(int(rng.poisson((hh / ppm) * (ww / ppm) * 6))):  # knots
        cv2.ellipse(
            img,
            (int(rng.integers(0, ww)), int(rng.integers(0, hh))),
            (int(rng.uniform(0.01, 0.03) * ppm) + 1, int(rng.uniform(0.005, 0.012) * ppm) + 1),
            0,
            0,
            360,
            _colour_tuple(colour * 0.35),
            -1,
            cv2.LINE_AA,
        )
    img = np.clip(img, 0, 1)
    return img if along_rows else np.ascontiguousarray(img.transpose(1, 0, 2))


def ceiling_texture(rng: np.random.Generator, h: int, w: int, ppm: float) -> np.ndarray:
    """Ceiling panels with vents, lamps and stains."""
    base = random_colour(rng, rng.uniform(0.0, 0.15), rng.uniform(0.75, 0.92))
    img = _base(rng, h, w, ppm, base, 0.12, 0.01, 1.5)
    panel = int(rng.uniform(0.5, 1.2) * ppm)
    line = _colour_tuple(base * 0.6)
    for k in range(0, w, panel):
        cv2.line(img, (k, 0), (k, h - 1), line, max(1, int(0.01 * ppm)))
    for k in range(0, h, panel):
        cv2.line(img, (0, k), (w - 1, k), line, max(1, int(0.01 * ppm)))
    draw_marks(rng, img, ppm, density=10.0, max_size_m=0.3, colourful=0.1)
    return _to_uint8(img)


def furniture_texture(
    rng: np.random.Generator, h: int, w: int, ppm: float, style: str
) -> np.ndarray:
    """A furniture surface: ``"wood"``, ``"stone"`` (speckled counter top) or ``"painted"``.

    Args:
        rng: random source.
        h: height in texels.
        w: width in texels.
        ppm: texels per metre.
        style: one of ``"wood"``, ``"stone"``, ``"painted"``.

    Returns:
        ``(h, w, 3)`` uint8.
    """
    if style == "wood":
        img = wood(rng, h, w, ppm, along_rows=w >= h)
        draw_marks(rng, img, ppm, density=30.0, max_size_m=0.08, colourful=0.1)
    elif style == "stone":
        base = random_colour(rng, rng.uniform(0.0, 0.3), rng.uniform(0.3, 0.8))
        img = _base(rng, h, w, ppm, base, 0.35, 0.002, 0.5)
        n = int((h / ppm) * (w / ppm) * 3000)
        xs, ys = rng.integers(0, w, n), rng.integers(0, h, n)
        img[ys, xs] *= rng.uniform(0.2, 1.8, (n, 1)).astype(np.float32)
        img = np.clip(cv2.GaussianBlur(img, (0, 0), 0.6), 0, 1)
        draw_marks(rng, img, ppm, density=30.0, max_size_m=0.06, colourful=0.1)
    elif style == "painted":
        base = random_colour(rng, rng.uniform(0.2, 0.7), rng.uniform(0.4, 0.85))
        img = _base(rng, h, w, ppm, base, 0.2, 0.005, 0.6)
        draw_marks(rng, img, ppm, density=50.0, max_size_m=0.1, colourful=0.2)
    else:
        raise ValueError(f"furniture_texture: unknown style {style!r}")
    return _to_uint8(img)


PATTERNS = ("stripes", "checker", "dots", "label", "rings", "blobs")
"""Object surface patterns."""


def object_texture(
    rng: np.random.Generator, h: int, w: int, ppm: float, palette: np.ndarray, pattern: str
) -> np.ndarray:
    """One face of a small object: a pattern in the object's palette plus fine detail.

    Args:
        rng: random source (a distractor with the same palette draws with another one).
        h: height in texels.
        w: width in texels.
        ppm: texels per metre.
        palette: colours, shape ``(K, 3)`` float in [0, 1], K >= 2.
        pattern: one of :data:`PATTERNS`.

    Returns:
        ``(h, w, 3)`` uint8.
    """
    c0, c1 = palette[0], palette[1]
    c2 = palette[2] if len(palette) > 2 else palette[1] * 0.5
    img = _base(rng, h, w, ppm, c0, 0.12, 0.002, 0.1)
    step = max(3, int(rng.uniform(0.01, 0.035) * ppm))
    if pattern == "stripes":
        angle = rng.uniform(0, np.pi)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        s = np.sin((xx * np.cos(angle) + yy * np.sin(angle)) * 2 * np.pi / (2 * step)) > 0
        img[s] = img[s] * 0.3 + 0.7 * c1
    elif pattern == "checker":
        yy, xx = np.mgrid[0:h, 0:w]
        s = ((xx // step) + (yy // step)) % 2 == 1
        img[s] = img[s] * 0.3 + 0.7 * c1
    elif pattern == "dots":
        for y in range(step // 2, h + step, step):
            for x in range(step // 2 + (y // step % 2) * step // 2, w + step, step):
                cv2.circle(img, (x, y), max(1, step // 3), _colour_tuple(c1), -1, cv2.LINE_AA)
    elif pattern == "label":
        band = (int(h * rng.uniform(0.2, 0.4)), int(h * rng.uniform(0.6, 0.85)))
        img[band[0] : band[1]] = img[band[0] : band[1]] * 0.2 + 0.8 * c1
        for k in range(int(rng.integers(1, 4))):
            y = band[0] + int((k + 1) * (band[1] - band[0]) / 4)
            _text(
                rng, img, (int(rng.integers(0, max(1, w // 4))), y), step * 0.8, _colour_tuple(c2)
            )
    elif pattern == "rings":
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        for r in range(int(1.5 * max(h, w)), 0, -step):
            col = c1 if (r // step) % 2 else c2
            cv2.circle(img, centre, r, _colour_tuple(col), -1, cv2.LINE_AA)
    elif pattern == "blobs":
        for _ in range(int(rng.integers(4, 12))):
            col = _colour_tuple(c1 if rng.random() < 0.6 else c2)
            r = int(rng.uniform(0.15, 0.4) * min(h, w)) + 1
            cv2.circle(
                img, (int(rng.integers(0, w)), int(rng.integers(0, h))), r, col, -1, cv2.LINE_AA
            )
    else:
        raise ValueError(f"object_texture: unknown pattern {pattern!r}")
    draw_marks(rng, img, ppm, density=300.0, max_size_m=0.03)
    edge = max(1, int(0.004 * ppm))
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), _colour_tuple(c2 * 0.6), edge)
    return _to_uint8(img)
