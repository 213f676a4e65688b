"""Progressive rendering (repeated ``mi.render`` passes, averaged) and EXR files with metadata.

Why progressive: a time budget ("equal-time comparison") and Ctrl-C both need an image that is
valid after any whole pass, and error curves need the running image after each pass. Pass ``i``
renders ``spp_per_pass`` samples per pixel with seed ``seed + i``; the result is the mean of the
passes weighted by their sample counts, which is the equal-weight mean when all passes have the
same count (only a final pass that completes ``spp`` can be smaller). The sum is kept on the device
in float64 (one small kernel per pass; a copy to the host only where a callback wants the running
image), so the mean of ``K`` passes is the float64 mean of ``K`` separate ``mi.render`` calls with
those seeds, rounded once to float32. The film's storage is averaged the same way and put back,
so the film holds the mean too.

Ctrl-C (SIGINT) ends the render after the pass it interrupts: while the passes run, the first
Ctrl-C only sets a flag that is read between passes, in plain Python, so that no
``KeyboardInterrupt`` is raised inside the Python code that Mitsuba and Dr.Jit call back from
C++ (an integrator's ``render``, a frozen function's state); a second one interrupts at once
(:class:`_StopRequests`). During a C++ integrator's ``render`` SIGINT is blocked on the calling
thread, away from the handler Mitsuba installs there, which can deadlock
(:func:`_sigint_blocked_here`).
"""
from __future__ import annotations

import contextlib
import math
import numbers
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import drjit as dr
import numpy as np

import mitsuba as mi

#: Header attributes every EXR file has; metadata keys must not collide with them.
_EXR_RESERVED = frozenset({
    "channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
    "screenWindowCenter", "screenWindowWidth", "type", "tiles", "chunkCount", "version", "name",
})
#: Header attribute that records the channel order (EXR files store channels sorted by name).
_CHANNEL_ORDER_KEY = "channel_order"


@dataclass
class PassInfo:
    """Progress of :func:`render_progressive`, given to its ``progress`` callable per pass."""
    pass_index: int            #: index of the pass just finished (0-based)
    spp: int                   #: samples per pixel accumulated so far
    spp_target: Optional[int]  #: requested total, or None under a pure time budget
    elapsed: float             #: seconds since the start, compilation included
    time_budget: Optional[float]  #: requested seconds, or None


@dataclass
class ProgressiveResult:
    """What :func:`render_progressive` accumulated."""
    image: np.ndarray          #: float32, H x W x C, mean of the passes
    spp: int                   #: samples per pixel in ``image``
    passes: int                #: number of passes averaged
    spp_per_pass: int          #: requested samples per pixel of each pass
    time_s: float              #: wall time of all passes, compilation included
    first_pass_s: float        #: wall time of the first pass (kernel compilation + render)
    seeds: List[int]           #: seed of each averaged pass
    integrator: str            #: the integrator's class name (e.g. ``PathIntegrator``)
    integrator_params: str     #: its parameters, ``str(integrator)`` where it has one
    channels: List[str]        #: channel names of ``image`` (``R, G, B`` for an RGB film)
    stats: Dict[str, Any] = field(default_factory=dict)  #: merged ``integrator.last_stats``
    interrupted: bool = False  #: True when Ctrl-C stopped the rendering early
    #: Means of the integrator's per-strategy images (``strategy_images``, ``st_images`` of
    #: lvc_bpt / bslc_bpt where they are switched on), by name; they add up to ``image``.
    strategy_images: Dict[str, np.ndarray] = field(default_factory=dict)

    def metadata(self, **extra: Any) -> Dict[str, str]:
        """EXR header metadata describing this result (see :func:`write_exr`).

        Args:
            extra: More items (e.g. ``integrator='lvc_bpt'``, ``scene=path``); they override the
                defaults of the same name.

        Returns:
            A flat ``str -> str`` dict; each stats item appears as ``stats.<name>``.
        """
        from . import __version__  # the package imports this module first
        meta: Dict[str, Any] = {
            "integrator": self.integrator,
            "integrator_params": self.integrator_params,
            "spp": self.spp,
            "passes": self.passes,
            "spp_per_pass": self.spp_per_pass,
            "time_s": f"{self.time_s:.6g}",
            "first_pass_s": f"{self.first_pass_s:.6g}",
            "seed": self.seeds[0] if self.seeds else "",
            "seeds": ",".join(str(s) for s in self.seeds),
            "interrupted": self.interrupted,
            "variant": mi.variant(),
            "mitsuba_version": mi.__version__,
            "drjit_version": dr.__version__,
            "bsblc_mi_version": __version__,
        }
        meta.update({f"stats.{k}": v for k, v in self.stats.items()})
        meta.update(extra)
        return {k: _meta_str(v) for k, v in meta.items()}


def _meta_str(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def describe_integrator(integrator: mi.Integrator) -> Tuple[str, str]:
    """``(class name, parameter description)`` of an integrator, never raising.

    Why: ``str()`` of a Python integrator that does not override ``to_string`` raises inside
    nanobind ("get_trampoline ... lookup failed").
    """
    try:
        name = integrator.class_name()
    except Exception:
        name = ""
    if not name or name in ("SamplingIntegrator", "Integrator", "AdjointIntegrator"):
        name = type(integrator).__name__
    try:
        params = str(integrator)
    except Exception:
        params = name
    return name, params


def _stat_value(value: Any) -> Any:
    """A Python scalar for a stats entry (Dr.Jit width-1 arrays are read back once per pass)."""
    if isinstance(value, (numbers.Number, str)):
        return value
    try:
        arr = np.asarray(value)
    except Exception:
        return str(value)
    if arr.size == 1:
        item = arr.reshape(-1)[0].item()
        return item
    return arr.tolist()


def _is_rate(key: str) -> bool:
    """A per-something quantity (``bytes_per_cached_vertex``, ``mean_candidates``): averaged."""
    return "_per_" in key or key.startswith(("per_", "mean", "avg", "ratio", "fraction"))


def merge_stats(total: Dict[str, Any], new: Mapping[str, Any], passes: int) -> Dict[str, Any]:
    """Merge one pass's ``last_stats`` into the running totals.

    Contract for ``integrator.last_stats`` (one ``mi.render`` call), by key name and value type:

    * a rate (key contains ``_per_`` or starts with ``per_``, ``mean``, ``avg``, ``ratio``,
      ``fraction``): averaged over the passes;
    * a time (float, key ends in ``_s``): summed;
    * any other integer (or bool): a count, summed;
    * any other float: averaged over the passes;
    * anything else (strings, lists): the latest pass's value.

    Args:
        total: Merged statistics of the previous ``passes - 1`` passes.
        new: The statistics of the latest pass.
        passes: Number of passes including the latest one.

    Returns:
        The merged statistics (a new dict).
    """
    merged = dict(total)
    for key, raw in new.items():
        value = _stat_value(raw)
        old = merged.get(key)
        numeric = isinstance(value, numbers.Real) and isinstance(old, numbers.Real)
        if not isinstance(value, numbers.Real):
            merged[key] = value
        elif not numeric:
            merged[key] = value  # first pass that reports it
        elif _is_rate(key) or (isinstance(value, float) and not key.endswith("_s")):
            mean = old + (value - old) / passes  # running mean over the passes
            keep_int = isinstance(value, numbers.Integral) and float(mean).is_integer()
            merged[key] = int(mean) if keep_int else float(mean)
        else:
            merged[key] = old + value
    return merged


def _caused_by_interrupt(error: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in the cause/context chain of ``error``."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return True
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return False


def _channel_names(film: mi.Film, n_channels: int) -> List[str]:
    """Channel names of a developed film, e.g. ``R, G, B`` or ``R, G, B, A, nn.X, ...``."""
    try:
        struct = film.bitmap().struct_()
        names = [struct[i].name for i in range(len(struct))]
        if len(names) == n_channels:
            return names
    except Exception:  # a film that was not developed through its own storage
        pass
    defaults = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}
    return defaults.get(n_channels, [f"C{i}" for i in range(n_channels)])


def _normalized_storage(film: mi.Film):
    """The film's raw storage (``film.develop(raw=True)``: the stored channels, then the weight)
    with each pixel divided by its weight (so its weight channel is 1), flat in float64 on the
    device, and its channel count; or ``(None, None)`` for a film without one.

    Why: a film's development is this, converted linearly to its pixel format; the passes' mean
    of it, stored back (``film_storage.store_raw``), makes the film develop the mean image, so
    ``film.write()`` after a progressive render writes what it returned."""
    try:
        raw = film.develop(raw=True)
    except Exception:
        return None, None
    stored = raw.shape[2]
    index = dr.arange(mi.UInt32, dr.width(raw.array))
    channel = index % stored
    weight = dr.gather(mi.Float, raw.array, index - channel + stored - 1)
    # A weight of 0 (no eye sample, e.g. ptracer) develops as 1.
    value = mi.Float64(raw.array) / mi.Float64(dr.select(weight != 0, weight, 1.0))
    return dr.select(channel == stored - 1, 1.0, value), stored


def _store_mean(film: mi.Film, storage_mean, stored: int) -> None:
    """Leaves ``film`` holding the mean of the passes (``_normalized_storage``); a film it
    cannot be put back into is left as it is, with a warning (the returned image is the mean
    either way)."""
    from .film_storage import store_raw
    try:
        store_raw(film, mi.Float(storage_mean), stored)
    except Exception as error:
        mi.Log(mi.LogLevel.Warn, "render_progressive: the film keeps the last pass's image, "
               f"not the mean of the passes ({error})")


def _strategy_images(integrator: mi.Integrator) -> Dict[str, Any]:
    """The last render's per-strategy images of lvc_bpt / bslc_bpt (``strategy_images``,
    ``st_images``; empty for other integrators or where they are off)."""
    images: Dict[str, Any] = {}
    for attribute in ("strategy_images", "st_images"):
        value = getattr(integrator, attribute, None)
        if isinstance(value, Mapping):
            images.update(value)
    return images


def _add(total, value, spp: int):
    """``total + spp * value`` on the device (``value * spp`` for the first pass's)."""
    return value * spp if total is None else total + value * spp


def _host_mean(total, spp: int, shape: tuple) -> np.ndarray:
    """The float64 sum ``total`` over ``spp``, rounded once to float32, as an image."""
    image = np.asarray(mi.Float(total / spp), dtype=np.float32).reshape(shape)
    return image if len(shape) == 3 else image[:, :, None]


def _positive(name: str, value: Optional[Union[int, float]], integral: bool) -> None:
    if value is None:
        return
    if integral and (not isinstance(value, numbers.Integral) or isinstance(value, bool)):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if not isinstance(value, numbers.Real) or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name} must be positive and finite, got {value!r}")


class _StopRequests:
    """Ctrl-C handling of :func:`render_progressive` (a context manager).

    While active, on the main thread where SIGINT has Python's default handler (scripts, and
    Jupyter, whose kernel installs it for a cell's run): the first SIGINT only sets
    ``requested``, read between passes; a second one raises ``KeyboardInterrupt`` at once while
    ``raise_on_second`` holds (the passes), and only sets the flag after them, so that the
    completed passes are never lost. Elsewhere nothing is installed: a program's own handler
    is left alone, and on another thread Ctrl-C interrupts the main thread, not the render."""

    def __init__(self):
        self.requested = False
        self.raise_on_second = True
        self._previous = None

    def _on_sigint(self, signum, frame):
        if self.requested and self.raise_on_second:
            self.raise_on_second = False  # (once: later ones cannot cut the result short)
            raise KeyboardInterrupt
        if not self.requested:
            self.requested = True
            try:  # (a closed or broken stderr must not raise here, inside a pass)
                print("\nbsblc_mi: Ctrl-C: stopping after this pass (Ctrl-C again stops at "
                      "once)", file=sys.stderr, flush=True)
            except (OSError, ValueError):
                pass

    def __enter__(self) -> "_StopRequests":
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _renders_in_cxx(integrator: mi.Integrator) -> bool:
    """Whether ``integrator.render`` is Mitsuba's C++ binding (``path``, ``ptracer``, ...), not
    a method written in Python (``lvc_bpt``, ``bslc_bpt``, ``prb``, ...)."""
    return not hasattr(type(integrator).render, "__code__")


@contextlib.contextmanager
def _sigint_blocked_here(block: bool):
    """Blocks SIGINT on the calling thread while active (where ``block`` and POSIX allows).

    Why: Mitsuba 3.9's binding of a C++ integrator's ``render`` installs a SIGINT handler of
    its own for the call (``ScopedSignalHandler``), which logs a message: it allocates memory,
    so a Ctrl-C that lands while the thread is inside ``malloc`` deadlocks the process (seen
    under load in about 3% of the CLI's Ctrl-C runs with ``path``: the stack showed the
    handler blocked on the allocator's lock, inside ``malloc`` of the same thread). Blocked
    here, the signal goes to another thread, idle or running a kernel, or waits until the
    call returns, where Python's handler (restored by Mitsuba) takes it."""
    if not block or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def render_progressive(scene: mi.Scene,
                       integrator: Optional[mi.Integrator] = None,
                       sensor: Union[int, mi.Sensor] = 0,
                       spp: Optional[int] = None,
                       time_budget: Optional[float] = None,
                       spp_per_pass: int = 1,
                       seed: int = 0,
                       progress: Optional[Callable[[PassInfo], None]] = None,
                       callback: Optional[Callable[[int, np.ndarray, float], None]] = None,
                       ) -> ProgressiveResult:
    """Render in passes of ``spp_per_pass`` samples until ``spp`` or ``time_budget`` is reached.

    Args:
        scene: The scene.
        integrator: The integrator; ``None`` uses the scene's.
        sensor: Sensor index or object.
        spp: Total samples per pixel. ``None`` with ``time_budget=None`` means the sensor
            sampler's ``sample_count`` (restored afterwards: ``mi.render(spp=k)`` leaves ``k``
            there); ``None`` with a time budget means no sample limit.
        time_budget: Stop starting new passes after this many seconds (at least one pass runs).
        spp_per_pass: Samples per pixel of each ``mi.render`` call (the last pass may use fewer
            to hit ``spp`` exactly).
        seed: Seed of the first pass; pass ``i`` uses ``seed + i``.
        progress: Called with a :class:`PassInfo` after each pass (for progress bars).
        callback: Called as ``callback(pass_index, running_image, elapsed)`` after each pass, with
            the running mean (float32 H x W x C numpy array, do not modify); it may raise
            ``KeyboardInterrupt`` to stop.

    Returns:
        The accumulated :class:`ProgressiveResult`. Ctrl-C ends the render after the pass it
        interrupts, a second Ctrl-C at once (where SIGINT has Python's default handler on the
        main thread, :class:`_StopRequests`; a program's own handler is left alone); either way,
        and on a ``KeyboardInterrupt`` from ``callback`` or ``progress``, the passes completed so
        far are returned with ``interrupted=True`` (a zero image if none completed).
        The sensor's film is left holding the mean image too (``film.develop()``, ``write()``),
        except for integrators with AOVs (``aov``, ``moment``), whose film holds the last pass.

    Raises:
        ValueError: a non-positive ``spp``, ``time_budget`` or ``spp_per_pass``.
    """
    _positive("spp", spp, integral=True)
    _positive("time_budget", time_budget, integral=False)
    _positive("spp_per_pass", spp_per_pass, integral=True)
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if integrator is None:
        integrator = scene.integrator()
    sensor_obj = scene.sensors()[sensor] if isinstance(sensor, numbers.Integral) else sensor
    sampler = sensor_obj.sampler()
    scene_spp = int(sampler.sample_count())  # mi.render(spp=k) leaves k in the sampler: restore it
    if spp is None and time_budget is None:
        spp = scene_spp
    name, params = describe_integrator(integrator)
    cxx_render = _renders_in_cxx(integrator)

    film = sensor_obj.film()
    # An integrator with AOVs (aov, moment) stores them after the weight channel: its film
    # keeps the last pass's image (the mean is returned all the same).
    try:
        film_mean = not integrator.aov_names()
    except Exception:
        film_mean = False
    # On the device, in float64: the sum of spp_i * image_i and the same sum of the film's
    # storage (one small kernel per pass; copies to the host only for a callback's image).
    total = storage_total = None
    shape = stored_channels = None
    strategy_totals: Dict[str, Any] = {}  # the same sums of each strategy image
    spp_done, seeds, stats = 0, [], {}
    first_pass_s = 0.0
    interrupted = False
    start = time.perf_counter()
    with _StopRequests() as stop:
        try:
            while True:
                pass_spp = spp_per_pass if spp is None else min(spp_per_pass, spp - spp_done)
                pass_seed = seed + len(seeds)
                with _sigint_blocked_here(cxx_render):
                    image = mi.render(scene, integrator=integrator, sensor=sensor_obj,
                                      spp=pass_spp, seed=pass_seed)
                shape = tuple(image.shape)
                new_total = _add(total, mi.Float64(image.array), pass_spp)
                if film_mean:
                    storage, stored_channels = _normalized_storage(film)
                    film_mean = storage is not None  # (a film without one once: never stored)
                new_storage = _add(storage_total, storage, pass_spp) if film_mean else None
                new_strategies = {key: _add(strategy_totals.get(key), mi.Float64(value.array),
                                            pass_spp)
                                  for key, value in _strategy_images(integrator).items()}
                dr.eval(new_total, new_storage, new_strategies)
                # One assignment after the pass is complete: Ctrl-C never leaves half a pass in.
                total, storage_total, strategy_totals, spp_done, seeds = (
                    new_total, new_storage, new_strategies, spp_done + pass_spp,
                    seeds + [pass_seed])
                elapsed = time.perf_counter() - start
                if len(seeds) == 1:
                    first_pass_s = elapsed
                last_stats = getattr(integrator, "last_stats", None)
                if isinstance(last_stats, Mapping):
                    stats = merge_stats(stats, last_stats, len(seeds))
                if progress is not None:
                    progress(PassInfo(len(seeds) - 1, spp_done, spp, elapsed, time_budget))
                if callback is not None:
                    callback(len(seeds) - 1, _host_mean(total, spp_done, shape), elapsed)
                if spp is not None and spp_done >= spp:
                    break
                if time_budget is not None and elapsed >= time_budget:
                    break
                if stop.requested:  # Ctrl-C during the pass: it is complete, stop here
                    break
        except KeyboardInterrupt:
            interrupted = True
        except Exception as e:
            if not _caused_by_interrupt(e):
                raise
            interrupted = True  # Ctrl-C inside mi.render's dr.custom arrives wrapped in RuntimeError
        finally:
            stop.raise_on_second = False  # from here on Ctrl-C only sets the flag
            sampler.set_sample_count(scene_spp)
        # (Also a Ctrl-C during the last pass: the render is whole, and reports the request.)
        interrupted = interrupted or stop.requested
        elapsed = time.perf_counter() - start
        # (An interrupted pass has cleared the film: then one completed pass is put back too.)
        if storage_total is not None and (len(seeds) > 1 or interrupted):
            _store_mean(film, storage_total / spp_done, stored_channels)

        mean = None if total is None else _host_mean(total, spp_done, shape)
        if mean is None:
            size = film.crop_size()
            n_channels = 3
            mean = np.zeros((int(size[1]), int(size[0]), n_channels), dtype=np.float32)
        return ProgressiveResult(
            image=mean, spp=spp_done, passes=len(seeds), spp_per_pass=spp_per_pass,
            time_s=elapsed, first_pass_s=first_pass_s, seeds=seeds, integrator=name,
            integrator_params=params, channels=_channel_names(film, mean.shape[2]), stats=stats,
            interrupted=interrupted,
            strategy_images={key: _host_mean(value, spp_done, shape)
                             for key, value in strategy_totals.items()})


def write_exr(path: Union[str, os.PathLike], image: np.ndarray,
              metadata: Optional[Mapping[str, Any]] = None,
              channels: Optional[Sequence[str]] = None) -> None:
    """Write a float32 EXR with string header attributes, atomically.

    The file is written to a temporary file in the same directory and renamed over ``path``, so
    an interrupted write never leaves a truncated file behind.

    Args:
        path: Output file name.
        image: H x W x C (or H x W) array; stored as float32.
        metadata: Items stored as string attributes (values go through ``str``, bools as
            ``true``/``false``); keys must not be standard EXR attribute names.
        channels: Channel names; default ``R, G, B`` (3 channels), ``R, G, B, A`` (4), ``Y`` (1).

    Raises:
        ValueError: bad image shape, channel names or metadata keys.
        OSError: the file cannot be written.
    """
    import OpenEXR  # deferred: only file I/O needs it

    pixels = np.asarray(image, dtype=np.float32)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[2] < 1:
        raise ValueError(f"image must be H x W x C, got shape {np.shape(image)}")
    n_channels = pixels.shape[2]
    if channels is None:
        defaults = {1: ["Y"], 3: ["R", "G", "B"], 4: ["R", "G", "B", "A"]}
        if n_channels not in defaults:
            raise ValueError(f"{n_channels} channels need explicit channel names")
        channels = defaults[n_channels]
    channels = list(channels)
    if len(channels) != n_channels or len(set(channels)) != n_channels:
        raise ValueError(f"need {n_channels} distinct channel names, got {channels}")

    header: Dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION,
                              "type": OpenEXR.scanlineimage}
    for key, value in (metadata or {}).items():
        if key == _CHANNEL_ORDER_KEY:
            continue  # derived from ``channels`` below (lets read_exr's metadata be written back)
        if key in _EXR_RESERVED:
            raise ValueError(f"metadata key '{key}' is reserved in EXR headers")
        header[str(key)] = _meta_str(value)
    header[_CHANNEL_ORDER_KEY] = ",".join(channels)
    data = {c: np.ascontiguousarray(pixels[:, :, i]) for i, c in enumerate(channels)}

    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp.exr",
                               dir=directory)
    os.close(fd)
    try:
        OpenEXR.File(header, data).write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0o022)  # the only portable way to read it is to set it
    os.umask(mask)
    return mask


def read_exr(path: Union[str, os.PathLike]) -> Tuple[np.ndarray, Dict[str, str]]:
    """Read an EXR written by :func:`write_exr` (or any float/half EXR).

    Args:
        path: The file.

    Returns:
        ``(image, metadata)``: float32 H x W x C in the written channel order (files from other
        writers: ``R, G, B, A`` first, then the rest by name), and the string header attributes
        other than the standard ones; ``metadata['channel_order']`` holds the comma-separated
        channel names of ``image``.

    Raises:
        OSError: the file is missing or not an EXR.
    """
    import OpenEXR

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: '{path}'")
    try:
        exr = OpenEXR.File(path, separate_channels=True)
        header = exr.header()
        data = {name: ch.pixels for name, ch in exr.channels().items()}
    except Exception as e:
        raise OSError(f"cannot read EXR file '{path}': {e}") from e
    order = header.get(_CHANNEL_ORDER_KEY)
    if isinstance(order, str) and set(order.split(",")) == set(data):
        names = order.split(",")
    else:
        rank = {"R": 0, "G": 1, "B": 2, "A": 3}
        names = sorted(data, key=lambda c: (rank.get(c, 4), c))
    image = np.stack([np.asarray(data[c], dtype=np.float32) for c in names], axis=-1)
    metadata = {k: v for k, v in header.items() if isinstance(v, str) and k not in _EXR_RESERVED}
    metadata[_CHANNEL_ORDER_KEY] = ",".join(names)
    return image, metadata
