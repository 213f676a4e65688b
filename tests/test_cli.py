"""Tests of bsblc_mi.cli: `bsblc render` in subprocesses (EXR with metadata, equality with the
Python API, Ctrl-C), every kind of bad input (one clear line, non-zero exit, no traceback), and
the hook for the compare module's subcommands."""
import importlib.machinery
import io
import os
import signal
import subprocess
import sys
import time
import types

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi
from bsblc_mi import cli

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), os.pardir)
CORNELL = os.path.join(ROOT, "examples", "scenes", "cornell_box.xml")
LIBLLVM15 = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so"
SMALL = ["-D", "res=16", "-D", "max_depth=3"]


def bsblc(*args, env_extra=None, timeout=120) -> subprocess.CompletedProcess:
    """Run ``python -m bsblc_mi ARGS`` (the same entry point as the console script)."""
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run([sys.executable, "-m", "bsblc_mi", *args], capture_output=True,
                          text=True, env=env, timeout=timeout)


def test_render_path_to_exr_matches_api(tmp_path):
    out = tmp_path / "sub" / "cb.exr"  # a missing directory is created
    proc = bsblc("render", CORNELL, "-o", str(out), *SMALL, "--integrator", "path",
                 "--param", "max_depth=4", "--spp", "4", "--spp-per-pass", "2", "--seed", "3",
                 "--variant", mi.variant())
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "4 spp" in proc.stdout
    image, meta = bsblc_mi.read_exr(out)
    assert (meta["integrator"], meta["spp"], meta["passes"], meta["seed"], meta["seeds"]) == (
        "path", "4", "2", "3", "3,4")
    assert "max_depth = 4" in meta["integrator_params"]
    assert meta["variant"] == mi.variant() and meta["interrupted"] == "false"
    assert meta["bsblc_mi_version"] == bsblc_mi.__version__
    assert meta["defines"] == "res=16,max_depth=3" and float(meta["time_s"]) > 0
    assert meta["scene"] == os.path.abspath(CORNELL)
    # The same render through the Python API gives the same pixels.
    scene = mi.load_file(CORNELL, res="16", max_depth="3")
    expected = bsblc_mi.render_progressive(
        scene, integrator=mi.load_dict({"type": "path", "max_depth": 4}), spp=4,
        spp_per_pass=2, seed=3)
    np.testing.assert_allclose(image, expected.image, rtol=1e-6, atol=1e-7)


def test_render_writes_strategy_images(tmp_path):
    """With strategy_images / st_images on, the render writes each strategy's mean image next
    to the output (OUT.<name>.exr, with the render's metadata); each set adds up to it."""
    out = tmp_path / "cb.exr"
    proc = bsblc("render", CORNELL, "-o", str(out), *SMALL, "--integrator", "lvc_bpt",
                 "--param", "max_depth=3", "--param", "strategy_images=true",
                 "--param", "st_images=true", "--spp", "3", "--variant", mi.variant())
    assert proc.returncode == 0, proc.stderr
    image, meta = bsblc_mi.read_exr(out)
    # the header records every parameter, the debug ones too, and Dr.Jit's version
    assert "st_images=True" in meta["integrator_params"], meta["integrator_params"]
    assert meta["drjit_version"] == dr.__version__
    strategies = ("emitter_hit", "nee", "connection", "light_tracing")
    pairs = [f"s{s}_t{t}" for s, t in bsblc_mi.lvc_bpt.st_pairs(3)]
    assert f"wrote {len(strategies) + len(pairs)} strategy images" in proc.stdout
    for names in (strategies, pairs):
        total = 0
        for name in names:
            part, meta = bsblc_mi.read_exr(tmp_path / f"cb.{name}.exr")
            assert meta["strategy"] == name and meta["spp"] == "3"
            total = total + part
        np.testing.assert_allclose(total, image, rtol=1e-4, atol=1e-5 * image.max())


def test_render_scene_integrator_default_spp_and_log(tmp_path):
    out = tmp_path / "cb.exr"
    proc = bsblc("render", CORNELL, "-o", str(out), *SMALL, "-D", "spp=3")
    assert proc.returncode == 0, proc.stderr
    meta = bsblc_mi.read_exr(out)[1]
    assert meta["spp"] == "3" and meta["integrator"] == "PathIntegrator"
    assert "bsblc: pass 1: 1/3 spp" in proc.stderr  # plain log: stderr is not a terminal
    quiet = bsblc("render", CORNELL, "-o", str(out), *SMALL, "--spp", "2", "--quiet")
    assert quiet.returncode == 0 and "pass" not in quiet.stderr


def test_render_time_budget(tmp_path):
    out = tmp_path / "t.exr"
    proc = bsblc("render", CORNELL, "-o", str(out), *SMALL, "--time", "0.5",
                 "--integrator", "ptracer")
    assert proc.returncode == 0, proc.stderr
    meta = bsblc_mi.read_exr(out)[1]
    assert int(meta["spp"]) >= 1 and float(meta["time_s"]) >= 0.5
    assert meta["integrator"] == "ptracer"


# `python -m bsblc_mi` with every thread's Python stack dumped on SIGUSR1 (faulthandler): a
# render that hangs is killed with its stacks in the failure message.
_WITH_STACK_DUMPS = ("import faulthandler, runpy, signal, sys; "
                     "faulthandler.register(signal.SIGUSR1, all_threads=True); "
                     "sys.argv[0] = 'bsblc'; runpy.run_module('bsblc_mi', run_name='__main__')")


def test_ctrl_c_writes_partial_image(tmp_path):
    out = tmp_path / "partial.exr"
    proc = subprocess.Popen([sys.executable, "-c", _WITH_STACK_DUMPS, "render", CORNELL,
                             "-o", str(out), *SMALL, "--time", "120"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stderr.readline()  # the log line of the first pass
        assert "pass 1" in first, first
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        try:
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGUSR1)
            time.sleep(2)
            proc.kill()
            stdout, stderr = proc.communicate()
            pytest.fail(f"bsblc render still running 60 s after Ctrl-C; its stacks:\n{stderr}")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == cli.EXIT_INTERRUPTED, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr
    image, meta = bsblc_mi.read_exr(out)
    assert meta["interrupted"] == "true" and int(meta["spp"]) >= 1
    assert np.all(np.isfinite(image)) and image.mean() > 0


def test_console_script_and_info():
    script = os.path.join(os.path.dirname(sys.executable), "bsblc")
    if not os.path.exists(script):
        pytest.skip("console script not installed next to the interpreter")
    proc = subprocess.run([script, "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and bsblc_mi.__version__ in proc.stdout
    info = bsblc("info")
    assert info.returncode == 0 and "libLLVM:" in info.stdout and "integrators:" in info.stdout


def bad_inputs(tmp_path):
    """(case id, argv, expected substring of the error line)."""
    bad_xml = tmp_path / "bad.xml"
    bad_xml.write_text('<scene version="3.0.0"><shape type="sphere"></scene>')
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    # An emitter the integrators reject inside render(), whose error mi.render wraps in one
    # that says only "(see above)".
    unsupported = tmp_path / "unsupported.xml"
    unsupported.write_text(
        '<scene version="3.0.0"><sensor type="perspective"><film type="hdrfilm">'
        '<integer name="width" value="8"/><integer name="height" value="8"/></film></sensor>'
        '<shape type="sphere"><emitter type="area">'
        '<texture type="checkerboard" name="radiance"/></emitter></shape></scene>')
    orthographic = tmp_path / "orthographic.xml"
    orthographic.write_text(
        '<scene version="3.0.0"><sensor type="orthographic"><film type="hdrfilm">'
        '<integer name="width" value="8"/><integer name="height" value="8"/></film></sensor>'
        '<shape type="rectangle"><emitter type="area"/></shape></scene>')
    out = str(tmp_path / "o.exr")
    return [
        ("sensor rejected inside render", ["render", str(orthographic), "-o", out, "--spp", "1",
                                           "--integrator", "lvc_bpt"],
         "the sensor 'OrthographicCamera' is not supported"),
        ("emitter rejected inside render", ["render", str(unsupported), "-o", out, "--spp", "1",
                                            "--integrator", "lvc_bpt"],
         "textured (spatially varying) radiance on a 'Sphere' shape is not supported"),
        ("missing scene", ["render", str(tmp_path / "nope.xml"), "-o", out], "not found"),
        ("xml parse error", ["render", str(bad_xml), "-o", out], "Start-end tags mismatch"),
        ("unknown integrator", ["render", CORNELL, "-o", out, "--integrator", "nope_bpt"],
         "unknown integrator 'nope_bpt'"),
        ("not an integrator", ["render", CORNELL, "-o", out, "--integrator", "diffuse"],
         "not an integrator"),
        ("bad param value", ["render", CORNELL, "-o", out, *SMALL, "--integrator", "path",
                             "--param", "max_depth=-5"], "max_depth"),
        ("bad param type", ["render", CORNELL, "-o", out, *SMALL, "--integrator", "path",
                            "--param", "max_depth=abc"], "max_depth"),
        ("unknown param", ["render", CORNELL, "-o", out, *SMALL, "--integrator", "path",
                           "--param", "foo=1"], "foo"),
        ("bad param syntax", ["render", CORNELL, "-o", out, "--integrator", "path",
                              "--param", "max_depth"], "KEY=VALUE"),
        ("param without integrator", ["render", CORNELL, "-o", out, "--param", "a=1"],
         "--param needs --integrator"),
        ("scalar variant", ["render", CORNELL, "-o", out, "--variant", "scalar_rgb"],
         "llvm_ad_"),
        ("unknown variant", ["render", CORNELL, "-o", out, "--variant", "llvm_ad_foo"],
         "unknown variant 'llvm_ad_foo'"),
        ("bad -D syntax", ["render", CORNELL, "-o", out, "-D", "res"], "bad -D 'res'"),
        ("bad -D value", ["render", CORNELL, "-o", out, "-D", "res=abc"], "abc"),
        ("unknown -D key", ["render", CORNELL, "-o", out, "-D", "nokey=1"], "nokey"),
        ("unwritable output", ["render", CORNELL, "-o", str(a_file / "o.exr")],
         "is not a directory"),
        ("output not exr", ["render", CORNELL, "-o", str(tmp_path / "o.png")], ".exr"),
        ("output is a directory", ["render", CORNELL, "-o", str(tmp_path / "d.exr")],
         "is a directory"),
        ("sensor out of range", ["render", CORNELL, "-o", out, *SMALL, "--sensor", "3"],
         "out of range"),
    ] + [  # a ValueError naming the key, raised by the package's own integrators
        (f"{name} bad param", ["render", CORNELL, "-o", out, *SMALL, "--integrator", name,
                               "--param", "max_depth=-7"], "max_depth")
        for name in bsblc_mi.available_integrators()
    ]


def test_bad_inputs_give_one_clear_line(tmp_path):
    (tmp_path / "d.exr").mkdir()
    failures = []
    for case, argv, expected in bad_inputs(tmp_path):
        proc = bsblc(*argv)
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        error_lines = [ln for ln in lines if ln.startswith("bsblc: error: ")]
        ok = (proc.returncode in (1, 2) and "Traceback" not in proc.stderr
              and len(error_lines) == 1 and expected in error_lines[0])
        if not ok:
            failures.append(f"{case}: rc={proc.returncode} stderr={proc.stderr!r}")
    assert not failures, "\n".join(failures)
    assert not os.path.exists(tmp_path / "o.exr")  # nothing written on errors


def test_argparse_errors_exit_2():
    proc = bsblc("render", CORNELL, "-o", "x.exr", "--spp", "0")
    assert proc.returncode == 2 and "positive integer" in proc.stderr
    assert "Traceback" not in proc.stderr
    both = bsblc("render", CORNELL, "-o", "x.exr", "--spp", "2", "--time", "1")
    assert both.returncode == 2 and "not allowed with" in both.stderr


def test_debug_shows_traceback(tmp_path):
    proc = bsblc("render", str(tmp_path / "nope.xml"), "-o", str(tmp_path / "o.exr"), "--debug")
    assert proc.returncode == 2 and "Traceback" in proc.stderr and "not found" in proc.stderr


@pytest.mark.skipif(not os.path.exists(LIBLLVM15), reason=f"{LIBLLVM15} not installed")
def test_llvm15_gives_message_not_abort(tmp_path):
    """With LLVM 15 the first kernel aborts the process (exit 134); the CLI must stop first."""
    proc = bsblc("render", CORNELL, "-o", str(tmp_path / "o.exr"), *SMALL, "--spp", "1",
                 env_extra={"DRJIT_LIBLLVM_PATH": LIBLLVM15})
    assert proc.returncode == 2, proc.stderr
    assert "libLLVM 15" in proc.stderr and "apt-get install libllvm19" in proc.stderr
    assert "DRJIT_LIBLLVM_PATH" in proc.stderr and "Traceback" not in proc.stderr


def test_clean_error_message_of_python_plugin():
    """A Python plugin's ValueError reaches Mitsuba's loader as a RuntimeError that embeds the
    traceback; the CLI keeps its last line (which names the key)."""
    class Picky(mi.SamplingIntegrator):
        def __init__(self, props):
            super().__init__(props)
            raise ValueError("'max_depth' must be >= 1, got -3")

    mi.register_integrator("picky_test", lambda props: Picky(props))
    with pytest.raises(RuntimeError) as info:
        mi.load_dict({"type": "picky_test"})
    assert "Traceback" in str(info.value)
    message = cli.clean_error_message(info.value)
    assert "Traceback" not in message and "\n" not in message
    assert message.endswith("ValueError: 'max_depth' must be >= 1, got -3")
    with pytest.raises(cli.CliError, match="max_depth"):
        cli.make_integrator("picky_test", {})


@pytest.mark.parametrize("text, value", [("8", 8), ("-1", -1), ("0.5", 0.5), ("1e-3", 1e-3),
                                         ("true", True), ("False", False), ("ggx", "ggx")])
def test_parse_value(text, value):
    parsed = cli.parse_value(text)
    assert parsed == value and type(parsed) is type(value)


class FakeStream(io.StringIO):
    def __init__(self, tty):
        super().__init__()
        self.tty = tty

    def isatty(self):
        return self.tty


@pytest.mark.parametrize("tty", [True, False])
def test_progress_printer(tty):
    stream = FakeStream(tty)
    printer = cli.ProgressPrinter(stream)
    for i in range(4):
        printer(bsblc_mi.render.PassInfo(i, 2 * (i + 1), 8, 0.001 * i, None))
    printer.finish()
    text = stream.getvalue()
    if tty:  # one bar redrawn in place, full at the end
        assert text.count("\r[") == 4 and "[" + "#" * 30 + "] 100.0% 8/8 spp" in text
        assert text.endswith("\n") and text.count("\n") == 1
    else:  # log lines, throttled to one per second after the first
        assert text == "bsblc: pass 1: 2/8 spp, 0.0 s\n"
    quiet = FakeStream(tty)
    cli.ProgressPrinter(quiet, enabled=False)(bsblc_mi.render.PassInfo(0, 1, 8, 0.0, None))
    assert quiet.getvalue() == ""


def test_compare_hook(monkeypatch):
    """build_parser() calls bsblc_mi.compare.register_cli(subparsers) when the module exists."""
    fake = types.ModuleType("bsblc_mi.compare")
    fake.__spec__ = importlib.machinery.ModuleSpec("bsblc_mi.compare", None)

    def register_cli(subparsers):
        sub = subparsers.add_parser("reference")
        sub.set_defaults(func=lambda args: 0)
    fake.register_cli = register_cli
    monkeypatch.setitem(sys.modules, "bsblc_mi.compare", fake)
    monkeypatch.setattr(bsblc_mi, "compare", fake, raising=False)
    args = cli.build_parser().parse_args(["reference"])
    assert args.func(args) == 0


def test_example_script(tmp_path):
    out = tmp_path / "example.exr"
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "examples", "render_example.py"),
                           "--integrator", "path", "--spp", "2", "--res", "16", "-o", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert bsblc_mi.read_exr(out)[1]["spp"] == "2"
