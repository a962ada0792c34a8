"""Many pixels of the MLX90640 conversion on uncertain (or float / sample-array) words, sharing each
subpage frame's auxiliary quantities (Vdd, Ta, gain, compensation pixel, Ta_r, 1/emissivity).

``mlx90640.pixel_temperature`` recomputes the frame's auxiliary quantities for every pixel; on the
core's uncertain values that is most of the cost, and on uncertain auxiliary words it would not
change the result (the same sources, the same arithmetic). :func:`pixel_temperatures` computes
them once per frame and then runs the same per-pixel steps (``mlx90640._to_core``), with the same
broken/outlier pixel correction. Pure (no ROS).
"""
from __future__ import annotations

from . import mlx90640 as mlx

__all__ = ["pixel_temperatures", "frame_for_pixel"]


def frame_for_pixel(frames, pixel, pattern=None):
    """Index of the frame among ``frames`` that measures ``pixel`` (its subpage), or raise."""
    pixel = mlx._check_pixel(pixel)
    subs = []
    for k, f in enumerate(frames):
        ctrl, sub = mlx.validate_frame(f)
        mode = mlx._mode(ctrl, pattern)
        if int(mlx.pixel_subpage(pixel, mode)) == sub:
            return k
        subs.append(sub)
    raise mlx.Mlx90640Error(f"pixel {pixel} is not measured in the given frame(s) (subpages {subs})")


def pixel_temperatures(params, frames, pixels, emissivity=0.95, tr=None, *, pattern=None, correct_bad=True):
    """To (degC) of each of ``pixels`` (a list, same order), each from the frame of its subpage
    among ``frames`` (sequences of 834 words; entries may be floats, sample arrays or uncertain
    values except words 832 and 833). ``emissivity`` / ``tr``: as in ``pixel_temperature`` (may be
    uncertain; shared by every pixel and frame). Equals ``pixel_temperature`` per pixel."""
    pixels = [mlx._check_pixel(p) for p in pixels]
    frames = list(frames)
    info = []
    for f in frames:
        ctrl, sub = mlx.validate_frame(f)
        info.append((ctrl, sub, mlx._mode(ctrl, pattern)))
    aux = {}
    bad = set(params.brokenPixels) | set(params.outlierPixels)
    out = []
    for p in pixels:
        # (each frame validated once above: validating a frame of uncertain words is a loop over them)
        k = next((i for i, (_, sub, mode) in enumerate(info) if int(mlx.pixel_subpage(p, mode)) == sub), None)
        if k is None:
            raise mlx.Mlx90640Error(f"pixel {p} is not measured in the given frame(s) (subpages "
                                    f"{[sub for _, sub, _ in info]})")
        ctrl, sub, mode = info[k]
        if k not in aux:
            aux[k] = mlx._Aux(params, frames[k], ctrl, sub, mode, emissivity, tr)
        words = frames[k]
        if correct_bad and p in bad:
            nb = mlx._bad_neighbours(params, p, mode)
            total = 0.0
            for j in nb:
                total = total + mlx._to_core(params, aux[k], mlx._signed(words[j]), *mlx._pixel_consts(params, j))
            out.append(total / len(nb))
        else:
            out.append(mlx._to_core(params, aux[k], mlx._signed(words[p]), *mlx._pixel_consts(params, p)))
    return out
