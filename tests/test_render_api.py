"""Tests of bsblc_mi.render: progressive rendering (pass count, spp-weighted mean against separate
mi.render calls, time budget, Ctrl-C, stats), EXR files (roundtrip, metadata, atomic writes, an
independent reader) and a smoke render of every example scene with Mitsuba's `path`."""
import glob
import os
import signal
import threading
import time

import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi
from bsblc_mi import render as R

EXAMPLES = os.path.join(os.path.dirname(__file__), os.pardir, "examples", "scenes")
CORNELL = os.path.join(EXAMPLES, "cornell_box.xml")


@pytest.fixture(scope="module")
def scene():
    return mi.load_file(CORNELL, res=16, spp=3, max_depth=4)


def assert_constant(image, value, shape=(16, 16, 3)):
    """The image of a constant-radiance integrator: exact in RGB variants, noisy in spectral."""
    assert image.shape == shape
    if mi.is_rgb:
        np.testing.assert_array_equal(image, np.full(shape, value, np.float32))
    else:
        assert np.all(np.isfinite(image)) and abs(image.mean() / value - 1) < 0.3


def separate_renders(scene, seeds, spps, integrator=None):
    """The oracle: independent mi.render calls, averaged with weights spp_i (float64)."""
    total = None
    for seed, spp in zip(seeds, spps):
        image = np.asarray(mi.render(scene, integrator=integrator, seed=seed, spp=spp),
                           dtype=np.float64) * spp
        total = image if total is None else total + image
    return (total / sum(spps)).astype(np.float32)


def test_equal_weight_mean_of_passes(scene):
    """K one-spp passes with seeds s..s+K-1 equal the average of K separate mi.render calls."""
    result = bsblc_mi.render_progressive(scene, spp=4, spp_per_pass=1, seed=7)
    assert (result.spp, result.passes, result.seeds) == (4, 4, [7, 8, 9, 10])
    assert result.image.dtype == np.float32 and result.image.shape == (16, 16, 3)
    np.testing.assert_array_equal(result.image, separate_renders(scene, [7, 8, 9, 10], [1] * 4))
    assert not result.interrupted
    assert result.channels == ["R", "G", "B"]
    assert result.integrator == "PathIntegrator" and "max_depth = 4" in result.integrator_params
    # An image that changes with the seed, or the comparison above would be vacuous.
    assert not np.array_equal(np.asarray(mi.render(scene, seed=7, spp=1)),
                              np.asarray(mi.render(scene, seed=8, spp=1)))


@pytest.mark.parametrize("integrator,film", [
    ("path", {}), ("lvc_bpt", {}),
    ("lvc_bpt", {"pixel_format": "rgba", "rfilter": {"type": "gaussian"}}),
    ("ptracer", {"pixel_format": "luminance"}),
])
def test_film_holds_the_mean_of_the_passes(integrator, film, tmp_path):
    """After a progressive render the film develops (and writes) the returned mean, not the
    last pass's image, in every pixel format (its storage is averaged, film_storage.py)."""
    film_dict = {"type": "hdrfilm", "width": 16, "height": 12, "pixel_format": "rgb", **film}
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": integrator, "max_depth": 4},
        "sensor": {"type": "perspective", "fov": 45, "film": film_dict,
                   "to_world": mi.ScalarTransform4f().look_at([0, 0, 4], [0, 0, 0], [0, 1, 0])},
        "light": {"type": "point", "position": [0.5, 1.5, 2.5], "intensity": {"type": "rgb", "value": 8}},
        "ball": {"type": "sphere", "bsdf": {"type": "diffuse"}},
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse"},
                  "to_world": mi.ScalarTransform4f().translate([0, -1, 0]).rotate([1, 0, 0], -90)
                  .scale(4)},
    })
    result = bsblc_mi.render_progressive(scene, spp=3, seed=1)
    film_obj = scene.sensors()[0].film()
    last = np.asarray(mi.render(scene, seed=3, spp=1))  # the last pass alone
    assert not np.allclose(result.image, last.reshape(result.image.shape), rtol=1e-3)
    mi.render(scene, seed=3, spp=1)  # ... which the film held; render the mean again
    result = bsblc_mi.render_progressive(scene, spp=3, seed=1)
    developed = np.asarray(film_obj.develop()).reshape(result.image.shape)
    # (hdrfilm develops to its component format, float16 by default)
    np.testing.assert_allclose(developed, result.image, rtol=1e-3, atol=1e-6)
    film_obj.write(str(tmp_path / "film.exr"))
    written = np.asarray(mi.Bitmap(str(tmp_path / "film.exr")), dtype=np.float32)
    np.testing.assert_allclose(written.reshape(result.image.shape), result.image,
                               rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("interrupted_pass", [2, 3])
def test_film_holds_the_mean_after_an_interrupt(interrupted_pass):
    """Ctrl-C during a pass (after the film was prepared for it) leaves the film holding the
    mean of the completed passes, also of a single one."""
    scene = mi.load_file(CORNELL, res=16, max_depth=4)
    integ = mi.load_dict({"type": "lvc_bpt", "max_depth": 4})
    calls = [0]
    trace = integ.trace_eye_paths

    def interrupted(*args, **kwargs):
        calls[0] += 1
        if calls[0] == interrupted_pass:
            raise KeyboardInterrupt
        return trace(*args, **kwargs)
    integ.trace_eye_paths = interrupted
    result = bsblc_mi.render_progressive(scene, integrator=integ, spp=5, seed=1)
    assert result.interrupted and result.passes == interrupted_pass - 1
    developed = np.asarray(scene.sensors()[0].film().develop()).reshape(result.image.shape)
    assert result.image.sum() > 0
    np.testing.assert_allclose(developed, result.image, rtol=1e-3, atol=1e-6)


def test_integrator_with_aovs_renders_progressively():
    """aov and moment store their channels after the film's weight: their film keeps the last
    pass (putting the mean back raised 'mismatched channel counts' after the last pass)."""
    scene = mi.load_file(CORNELL, res=16, max_depth=4)
    for integ in ({"type": "aov", "aovs": "dd.y:depth", "img": {"type": "path"}},
                  {"type": "moment", "img": {"type": "path"}}):
        result = bsblc_mi.render_progressive(scene, integrator=mi.load_dict(integ), spp=3)
        assert result.passes == 3 and np.all(np.isfinite(result.image)) and result.image.any()


def test_strategy_images_are_averaged_over_the_passes():
    """An lvc_bpt render's per-strategy images (strategy_images, st_images) come back as the
    means of the passes, as the image does: equal to separate renders' images, averaged."""
    scene = mi.load_file(CORNELL, res=16, max_depth=3)
    integ = mi.load_dict({"type": "lvc_bpt", "max_depth": 3, "strategy_images": True,
                          "st_images": True})
    result = bsblc_mi.render_progressive(scene, integrator=integ, spp=3, seed=4)
    separate = {}
    for seed in (4, 5, 6):
        mi.render(scene, integrator=integ, spp=1, seed=seed)
        for key, value in {**integ.strategy_images, **integ.st_images}.items():
            separate[key] = separate.get(key, 0.0) + np.asarray(value, dtype=np.float64) / 3
    assert set(result.strategy_images) == set(separate) and len(separate) > 4
    for key, value in separate.items():
        np.testing.assert_allclose(result.strategy_images[key], value, rtol=1e-6, atol=1e-7,
                                   err_msg=key)
    assert not bsblc_mi.render_progressive(scene, spp=1).strategy_images  # path has none


def test_last_pass_completes_spp(scene):
    result = bsblc_mi.render_progressive(scene, spp=5, spp_per_pass=2, seed=0)
    assert (result.spp, result.passes, result.seeds, result.spp_per_pass) == (5, 3, [0, 1, 2], 2)
    np.testing.assert_allclose(result.image, separate_renders(scene, [0, 1, 2], [2, 2, 1]),
                               rtol=1e-6, atol=1e-7)


def test_default_spp_is_sampler_sample_count(scene):
    mi.render(scene, spp=1)  # leaves 1 in the sampler...
    scene.sensors()[0].sampler().set_sample_count(3)
    result = bsblc_mi.render_progressive(scene, spp_per_pass=2)
    assert result.spp == 3 and result.passes == 2
    assert scene.sensors()[0].sampler().sample_count() == 3  # ...render_progressive restores it
    again = bsblc_mi.render_progressive(scene, spp_per_pass=2)
    assert again.spp == 3


def test_time_budget_stops(scene):
    budget = 0.4
    bsblc_mi.render_progressive(scene, spp=1)  # compile outside the timed run
    result = bsblc_mi.render_progressive(scene, time_budget=budget)
    assert result.time_s >= budget and result.passes >= 2
    per_pass = result.time_s / result.passes
    assert result.time_s < budget + 10 * per_pass + 0.5  # stopped right after the budget
    assert result.spp == result.passes  # one spp per pass, no spp limit
    tiny = bsblc_mi.render_progressive(scene, time_budget=1e-9)
    assert tiny.passes == 1  # at least one pass


def test_spp_limit_with_time_budget(scene):
    result = bsblc_mi.render_progressive(scene, spp=2, time_budget=1000.0)
    assert result.spp == 2 and result.passes == 2


def test_keyboard_interrupt_returns_partial_image(scene):
    seen = []

    def callback(index, image, elapsed):
        seen.append((index, image.copy(), elapsed))
        if index == 2:
            raise KeyboardInterrupt

    result = bsblc_mi.render_progressive(scene, spp=100, seed=3, callback=callback)
    assert result.interrupted and result.passes == 3 and result.spp == 3
    np.testing.assert_array_equal(result.image, separate_renders(scene, [3, 4, 5], [1] * 3))
    np.testing.assert_array_equal(seen[0][1], separate_renders(scene, [3], [1]))
    assert [s[0] for s in seen] == [0, 1, 2]
    assert seen[0][2] <= seen[1][2] <= seen[2][2]


@pytest.fixture
def default_sigint():
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        pytest.skip("SIGINT has a handler other than Python's default here")
    yield
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_ctrl_c_stops_after_the_pass(scene, default_sigint):
    """The first Ctrl-C only asks for a stop, which takes effect after the pass."""
    returned = []

    def callback(index, image, elapsed):
        if index == 1:
            signal.raise_signal(signal.SIGINT)
            returned.append(index)  # (no KeyboardInterrupt raised here)

    result = bsblc_mi.render_progressive(scene, spp=100, seed=3, callback=callback)
    assert returned == [1] and result.interrupted and result.passes == 2 and result.spp == 2
    np.testing.assert_array_equal(result.image, separate_renders(scene, [3, 4], [1, 1]))


def test_second_ctrl_c_stops_at_once(scene, default_sigint):
    raised = []

    def callback(index, image, elapsed):
        signal.raise_signal(signal.SIGINT)
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt:
            raised.append(index)
            raise

    result = bsblc_mi.render_progressive(scene, spp=100, seed=3, callback=callback)
    assert raised == [0] and result.interrupted and result.passes == 1


def test_ctrl_c_during_a_pass_keeps_whole_passes(default_sigint):
    """SIGINT from another thread while lvc_bpt's render (Python code called from C++) runs: that
    pass completes and is the last, and the result is the mean of whole passes."""
    scene = mi.load_file(CORNELL, res=48, max_depth=4)
    integrator = mi.load_dict({"type": "lvc_bpt", "max_depth": 4})
    calls = []  # [start, end] of each integrator.render call; end None if it never returned
    render = integrator.render

    def timed_render(*args, **kwargs):
        calls.append([time.perf_counter(), None])
        out = render(*args, **kwargs)
        calls[-1][1] = time.perf_counter()
        return out

    integrator.render = timed_render
    sent = []

    def send():
        sent.append(time.perf_counter())
        os.kill(os.getpid(), signal.SIGINT)

    timer = threading.Timer(0.5, send)
    try:
        result = bsblc_mi.render_progressive(
            scene, integrator, time_budget=120.0, seed=5, spp_per_pass=4,
            progress=lambda info: info.pass_index == 0 and timer.start())
    finally:
        timer.cancel()
        del integrator.render
    assert result.interrupted and sent and result.passes == len(calls)
    # The pass that ran when the signal came completed (end set), and no other one began.
    running = [c for c in calls if c[0] <= sent[0]][-1]
    assert running[1] is not None and (calls[-1] is running or calls[-1][0] > sent[0])
    assert sum(c[0] > sent[0] for c in calls) <= 1
    expected = separate_renders(scene, result.seeds, [4] * result.passes, integrator)
    np.testing.assert_array_equal(result.image, expected)


def test_ctrl_c_in_the_last_pass_is_reported(scene, default_sigint):
    """The render is whole, and says that a stop was asked (a caller's loop can stop on it)."""
    result = bsblc_mi.render_progressive(
        scene, spp=2, callback=lambda i, image, t: i == 1 and signal.raise_signal(signal.SIGINT))
    assert result.passes == 2 and result.interrupted


def test_ctrl_c_after_the_passes_keeps_the_result(scene, default_sigint, monkeypatch):
    """Two Ctrl-C while the result is built (after the passes) neither raise nor lose it."""
    host_mean = R._host_mean

    def interrupted_host_mean(*args):
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGINT)
        return host_mean(*args)

    monkeypatch.setattr(R, "_host_mean", interrupted_host_mean)
    result = bsblc_mi.render_progressive(scene, spp=2, seed=3)  # (no KeyboardInterrupt)
    assert result.passes == 2
    np.testing.assert_array_equal(result.image, separate_renders(scene, [3, 4], [1, 1]))


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="POSIX signal masks")
@pytest.mark.parametrize("integrator, blocked", [("path", True), ("ptracer", True),
                                                 ("lvc_bpt", False)])
def test_sigint_is_blocked_during_a_cxx_integrators_render(scene, monkeypatch, integrator,
                                                           blocked):
    """Mitsuba's binding of a C++ integrator's render installs a SIGINT handler that allocates
    (a Ctrl-C inside malloc deadlocked the CLI): the main thread blocks SIGINT for those calls
    only, and unblocks it after."""
    masks = []
    render = mi.render

    def recording_render(*args, **kwargs):
        masks.append(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))
        return render(*args, **kwargs)

    monkeypatch.setattr(mi, "render", recording_render)
    integ = mi.load_dict({"type": integrator, "max_depth": 3})
    assert R._renders_in_cxx(integ) == blocked
    result = bsblc_mi.render_progressive(scene, integ, spp=2)
    assert result.passes == 2 and masks == [blocked, blocked]
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])


def test_own_sigint_handler_is_left_alone(scene):
    seen = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))
    try:
        result = bsblc_mi.render_progressive(
            scene, spp=3, callback=lambda i, image, t: signal.raise_signal(signal.SIGINT))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert seen == [signal.SIGINT] * 3 and not result.interrupted and result.passes == 3


def test_interrupt_before_first_pass(scene, monkeypatch):
    def interrupted_render(*args, **kwargs):
        raise KeyboardInterrupt
    monkeypatch.setattr(mi, "render", interrupted_render)
    result = bsblc_mi.render_progressive(scene, spp=4)
    assert result.interrupted and result.passes == 0 and result.spp == 0
    assert result.image.shape == (16, 16, 3) and not result.image.any()


class InterruptedInsideRender(mi.SamplingIntegrator):
    """Raises KeyboardInterrupt while mi.render traces its third pass (as Ctrl-C would)."""

    def sample(self, scene, sampler, ray, medium=None, active=True):
        self.traced = getattr(self, "traced", 0) + 1
        if self.traced == 3:
            raise KeyboardInterrupt
        return mi.Spectrum(0.25), mi.Bool(True), []


def test_interrupt_inside_mi_render(scene):
    """mi.render wraps the KeyboardInterrupt into a RuntimeError (dr.custom); still a Ctrl-C."""
    result = bsblc_mi.render_progressive(scene, integrator=InterruptedInsideRender(mi.Properties()),
                                         spp=10)
    assert result.interrupted and result.passes == 2 and result.spp == 2
    assert_constant(result.image, 0.25)


def test_other_errors_propagate(scene, monkeypatch):
    def failing_render(*args, **kwargs):
        raise RuntimeError("kernel failed")
    monkeypatch.setattr(mi, "render", failing_render)
    with pytest.raises(RuntimeError, match="kernel failed"):
        bsblc_mi.render_progressive(scene, spp=1)


def test_progress_calls(scene):
    infos = []
    bsblc_mi.render_progressive(scene, spp=3, spp_per_pass=2, progress=infos.append)
    assert [(i.pass_index, i.spp, i.spp_target) for i in infos] == [(0, 2, 3), (1, 3, 3)]


@pytest.mark.parametrize("kwargs", [dict(spp=0), dict(spp=2.5), dict(spp_per_pass=0),
                                    dict(time_budget=-1.0), dict(time_budget=float("nan")),
                                    dict(seed=-1)])
def test_bad_arguments(scene, kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        bsblc_mi.render_progressive(scene, **kwargs)


class ConstantWithStats(mi.SamplingIntegrator):
    """Renders a constant and reports per-pass statistics like the project's integrators."""

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.last_stats = {}

    def sample(self, scene, sampler, ray, medium=None, active=True):
        return mi.Spectrum(0.5), mi.Bool(True), []

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        # The C++ base render re-enters this override once (with a UInt32 seed): count the outer.
        if getattr(self, "inside", False):
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        self.passes = getattr(self, "passes", 0) + 1
        index = self.passes - 1
        self.last_stats = {"nonfinite_samples": 1, "light_vertices": 10 * (index + 1),
                           "mean_candidates": float(index), "mode": f"pass{index}",
                           "width1": mi.UInt32(5)}
        self.inside = True
        try:
            return super().render(scene, sensor, seed, spp, develop, evaluate)
        finally:
            self.inside = False


def test_stats_are_merged(scene):
    result = bsblc_mi.render_progressive(scene, integrator=ConstantWithStats(), spp=3)
    assert_constant(result.image, 0.5)
    assert result.stats == {"nonfinite_samples": 3, "light_vertices": 60,
                            "mean_candidates": 1.0, "mode": "pass2", "width1": 15}
    meta = result.metadata()
    assert meta["stats.light_vertices"] == "60" and meta["stats.mode"] == "pass2"
    assert meta["integrator"] == "ConstantWithStats"  # no to_string(): class name, no crash


def test_merge_stats_rules():
    first = {"n": 2, "r": 1.0, "s": "a", "render_s": 0.5, "bytes_per_vertex": 92,
             "light_paths_per_pass": 100}
    total = R.merge_stats({}, first, 1)
    assert total == first
    total = R.merge_stats(total, {"n": 3, "r": 3.0, "s": "b", "render_s": 0.25,
                                  "bytes_per_vertex": 92, "light_paths_per_pass": 200}, 2)
    assert total == {"n": 5, "r": 2.0, "s": "b", "render_s": 0.75, "bytes_per_vertex": 92,
                     "light_paths_per_pass": 150}
    assert type(total["bytes_per_vertex"]) is int


def test_result_metadata(scene):
    result = bsblc_mi.render_progressive(scene, spp=2, seed=5)
    meta = result.metadata(integrator="path", scene="cornell")
    for key in ["integrator", "integrator_params", "spp", "passes", "time_s", "first_pass_s",
                "seed", "seeds", "variant", "bsblc_mi_version", "mitsuba_version",
                "interrupted"]:
        assert key in meta and isinstance(meta[key], str)
    assert (meta["integrator"], meta["spp"], meta["seed"], meta["seeds"]) == ("path", "2", "5",
                                                                              "5,6")
    assert meta["variant"] == mi.variant() and meta["interrupted"] == "false"
    assert meta["bsblc_mi_version"] == bsblc_mi.__version__ and meta["scene"] == "cornell"


def test_exr_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    image = rng.standard_normal((5, 7, 3)).astype(np.float32) * 100
    image[0, 0] = [np.inf, -np.inf, 0.0]
    meta = {"integrator": "lvc_bpt", "integrator_params": "LVCBPT[\n  max_depth = 8\n]",
            "spp": 16, "ok": True, "stats.nonfinite_samples": 0}
    path = tmp_path / "a.exr"
    bsblc_mi.write_exr(path, image, meta)
    back, back_meta = bsblc_mi.read_exr(path)
    np.testing.assert_array_equal(back, image)
    assert back_meta == {"integrator": "lvc_bpt", "integrator_params": meta["integrator_params"],
                         "spp": "16", "ok": "true", "stats.nonfinite_samples": "0",
                         "channel_order": "R,G,B"}
    mask = os.umask(0o022)
    os.umask(mask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600
    # An independent reader (Mitsuba's Bitmap) sees the same pixels.
    bitmap = np.asarray(mi.Bitmap(str(path)), dtype=np.float32)
    np.testing.assert_array_equal(bitmap, image)
    # read_exr's metadata can be written back unchanged.
    bsblc_mi.write_exr(path, back, back_meta)
    assert bsblc_mi.read_exr(path)[1] == back_meta


def test_exr_named_channels_keep_order(tmp_path):
    image = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    names = ["R", "G", "B", "nn.X", "albedo.Y"]
    bsblc_mi.write_exr(tmp_path / "aov.exr", image, {}, names)
    back, meta = bsblc_mi.read_exr(tmp_path / "aov.exr")
    np.testing.assert_array_equal(back, image)
    assert meta["channel_order"] == ",".join(names)


def test_exr_bad_input(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        bsblc_mi.write_exr(tmp_path / "x.exr", np.zeros((2, 2, 3)), {"compression": "none"})
    with pytest.raises(ValueError, match="channel names"):
        bsblc_mi.write_exr(tmp_path / "x.exr", np.zeros((2, 2, 5)), {})
    with pytest.raises(FileNotFoundError):
        bsblc_mi.read_exr(tmp_path / "missing.exr")
    (tmp_path / "junk.exr").write_text("not an exr")
    with pytest.raises(OSError):
        bsblc_mi.read_exr(tmp_path / "junk.exr")


def test_exr_write_is_atomic(tmp_path, monkeypatch):
    """A write that fails midway leaves the previous file intact and no temporary file."""
    import OpenEXR
    path = tmp_path / "keep.exr"
    old = np.ones((2, 2, 3), np.float32)
    bsblc_mi.write_exr(path, old, {"spp": 1})

    class FailingFile:
        def __init__(self, header, channels):
            pass

        def write(self, filename):
            with open(filename, "wb") as f:
                f.write(b"partial")
            raise KeyboardInterrupt  # Ctrl-C in the middle of writing

    monkeypatch.setattr(OpenEXR, "File", FailingFile)
    with pytest.raises(KeyboardInterrupt):
        bsblc_mi.write_exr(path, np.zeros((2, 2, 3)), {"spp": 2})
    monkeypatch.undo()
    image, meta = bsblc_mi.read_exr(path)
    np.testing.assert_array_equal(image, old)
    assert meta["spp"] == "1"
    assert sorted(os.listdir(tmp_path)) == ["keep.exr"]


@pytest.mark.parametrize("path", sorted(glob.glob(os.path.join(EXAMPLES, "*.xml"))),
                         ids=os.path.basename)
def test_example_scene_renders_with_path(path):
    """Every example scene declares spp/res/max_depth and renders with `path` (16x16, 2 spp)."""
    scene = mi.load_file(path, spp=2, res=16, max_depth=4)  # undeclared defaults would raise
    integrator = mi.load_dict({"type": "path", "max_depth": 4})
    result = bsblc_mi.render_progressive(scene, integrator=integrator)
    assert result.spp == 2 and result.image.shape == (16, 16, 3)
    assert np.all(np.isfinite(result.image)) and result.image.mean() > 1e-3


def test_example_scenes_exist():
    names = {os.path.basename(p) for p in glob.glob(os.path.join(EXAMPLES, "*.xml"))}
    assert {"cornell_box.xml", "glass_ggx.xml", "point_light.xml",
            "glossy_caustic.xml"} <= names
