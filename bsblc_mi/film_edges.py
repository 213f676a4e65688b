"""The image's edges with a wide reconstruction filter (Mitsuba's default ``gaussian``).

Mitsuba's ``path`` puts eye samples through the filter and divides each pixel by the sum of the
filter weights it received, so an edge pixel is the filter-weighted mean of the samples that
reach it: with ``sample_border = false`` (the default) samples lie inside the image only, with
``true`` also in a border as wide as the filter (``eye_sample_region``).

A light-tracing splat is spread over the pixels of its footprint with weights that sum to one;
the part of a footprint that falls outside the image is dropped. Averaged over splats spread
uniformly over the image, a pixel within the filter radius of an edge receives the fraction
``splat_coverage`` (< 1) of what an interior pixel does, and no splats come from outside
the image (a sensor gives no direction to points it does not see). So without a sample border
light tracing's image divided by the coverage is the same filter-weighted mean over the image
as the eye samples' (edge pixels were 5% too dark with the gaussian filter, 16% with light
tracing alone); with a sample border the eye samples cover the border themselves (light
tracing gives no weight there: the camera density of a point outside the image is 0).
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np

#: Quadrature points per pixel and axis of ``splat_coverage`` (error about 1e-4).
_POINTS_PER_PIXEL = 32


def eye_sample_region(film: mi.Film) -> tuple:
    """(width, height, first pixel x, y) of the pixels eye samples are drawn in, in film
    coordinates: the crop window, grown by the filter's border with ``sample_border``."""
    width, height = film.crop_size()
    x0, y0 = film.crop_offset()
    if film.sample_border():
        border = film.rfilter().border_size()
        return width + 2 * border, height + 2 * border, x0 - border, y0 - border
    return width, height, x0, y0


def _profile(rfilter: mi.ReconstructionFilter, pixels: int) -> np.ndarray:
    """Coverage along one axis of ``pixels`` pixels (the filters are separable): the middle row
    of a block ``2 border + 1`` rows high, which no footprint leaves vertically."""
    border = rfilter.border_size()
    rows, k = 2 * border + 1, _POINTS_PER_PIXEL
    block = mi.ImageBlock(mi.ScalarVector2u(pixels, rows), mi.ScalarPoint2i(0, 0), 1, rfilter,
                          normalize=True)
    block.clear()
    index = dr.arange(mi.UInt32, pixels * rows * k * k)
    column, row = index % (pixels * k), index // (pixels * k)
    pos = (mi.Point2f(mi.Float(column), mi.Float(row)) + 0.5) / k
    block.put(pos, [dr.full(mi.Float, 1.0 / (k * k), dr.width(index))])
    profile = np.asarray(block.tensor())[border, :, 0].astype(np.float64)
    # Exactly 1 beyond the filter's reach of both edges (the atomic sums differ in the last
    # bits from run to run).
    inner = np.arange(pixels)
    profile[(inner >= border) & (inner < pixels - border)] = 1.0
    return profile


_COVERAGE = {}  # (filter, its radius, width, height) -> coverage (one per film set-up)


def splat_coverage(film: mi.Film):
    """The coverage ``W[y, x]`` of the crop window's pixels (1 away from the edges, see the
    module note) as an array of shape (height, width, 1), or ``None`` where no correction is
    needed: a box filter (its footprint is one pixel) or a sample border. Computed once per
    filter and crop size (0.1 to 0.3 s at 1920x1080)."""
    rfilter = film.rfilter()
    if rfilter.is_box_filter() or film.sample_border():
        return None
    width, height = film.crop_size()
    key = (rfilter.class_name(), float(rfilter.radius()), int(width), int(height))
    if key not in _COVERAGE:
        _COVERAGE[key] = np.outer(_profile(rfilter, height), _profile(rfilter, width))[:, :, None]
    return _COVERAGE[key]
