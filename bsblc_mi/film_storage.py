"""The film's own storage after a render: what ``film.develop()``, ``film.bitmap()`` and
``film.write()`` read.

An LVC-BPT render keeps its eye samples and its light-tracing splats in separate image blocks
(their weights differ: an eye sample has weight 1, a splat weight 0) and develops each through
the film. Mitsuba's films offer no way to put a developed image back, so the film would be
left holding the last block developed. ``store_raw`` instead writes the sum in the film's raw
storage space (the channels of ``film.develop(raw=True)``: colour as the film stores it, alpha,
weight): each pixel's eye sums plus its weight times the splat value, so that the film's own
(linear) development gives eye image + light-tracing image.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi


def combined_raw(eye_raws: list, splat_raw: mi.TensorXf, splat_scale: mi.Float) -> mi.Float:
    """The raw storage, flattened (pixel-major, channels last), of eye samples plus splats.

    Args:
        eye_raws: ``film.develop(raw=True)`` of each eye block (their weights are the same
            samples' weights; the last channel is the weight).
        splat_raw: ``film.develop(raw=True)`` of the splat block (its weight channel is unused:
            the film develops a weight of 0 as 1).
        splat_scale: per pixel, the factor of the splat values (1 / passes, over the edge
            coverage of film_edges.py).
    """
    channels = eye_raws[0].shape[2]
    index = dr.arange(mi.UInt32, dr.width(eye_raws[0].array))
    channel, pixel = index % channels, index // channels
    weight = dr.gather(mi.Float, eye_raws[0].array, pixel * channels + channels - 1)
    eye = eye_raws[0].array
    for raw in eye_raws[1:]:
        eye = eye + raw.array
    # The film divides by any weight but 0, which it takes as 1 (no eye sample fell there); a
    # filter with negative lobes (lanczos) gives negative weights at low sample counts.
    scale = dr.gather(mi.Float, splat_scale, pixel) * dr.select(weight != 0, weight, 1.0)
    return dr.select(channel == channels - 1, weight, eye + scale * splat_raw.array)


def store_raw(film: mi.Film, raw: mi.Float, channels: int) -> None:
    """Replaces the film's storage with ``raw`` (``combined_raw``): one box-filtered sample at
    each pixel centre carries the pixel's raw channels (a box filter's weight there is 1)."""
    width, height = film.crop_size()
    block = mi.ImageBlock(size=film.crop_size(), offset=film.crop_offset(),
                          channel_count=channels, rfilter=mi.load_dict({"type": "box"}),
                          border=False)
    block.clear()
    pixel = dr.arange(mi.UInt32, width * height)
    pos = (mi.Point2f(mi.Float(pixel % width), mi.Float(pixel // width)) + 0.5
           + mi.Point2f(film.crop_offset()))
    block.put(pos, [dr.gather(mi.Float, raw, pixel * channels + c) for c in range(channels)])
    film.prepare([])
    film.put_block(block)
