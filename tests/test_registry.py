"""Tests of bsblc_mi.registry and bsblc_mi._llvm: registration per variant, re-registration on
mi.set_variant, the scalar-variant errors and the libLLVM check.

Variant switches run in subprocesses (the test process stays in conftest's llvm_ad_rgb). A
throwaway integrator module written to a temporary directory stands in for lvc_bpt/bslc_bpt, so
these tests do not depend on the real integrators.
"""
import os
import subprocess
import sys
import textwrap

import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi
from bsblc_mi import _llvm, registry

LIBLLVM15 = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so"

# A minimal integrator module in the shape registry.INTEGRATORS expects: a SamplingIntegrator
# subclass that checks the variant in __init__ and renders a constant.
DUMMY_MODULE = '''
import mitsuba as mi
import bsblc_mi

class DummyIntegrator(mi.SamplingIntegrator):
    def __init__(self, props):
        bsblc_mi.require_jit_variant()
        super().__init__(props)
        self.value = props.get("value", 0.5)
        if self.value < 0:
            raise ValueError(f"'value' must be >= 0, got {self.value}")

    def sample(self, scene, sampler, ray, medium=None, active=True):
        return mi.Spectrum(self.value), mi.Bool(True), []

    def to_string(self):
        return f"DummyIntegrator[value={self.value}]"
'''

# Prelude of the subprocess scripts: the dummy module on sys.path and in the registry's table.
PRELUDE = '''
import sys
sys.path.insert(0, {tmp!r})
import mitsuba as mi
import numpy as np
'''
ADD_DUMMY = '''
import bsblc_mi
from bsblc_mi import registry
registry.INTEGRATORS["dummy_bpt"] = ("bsblc_test_dummy", "DummyIntegrator")
'''
SCENE_XML = '''
SCENE_XML = """<scene version="3.0.0">
  <integrator type="dummy_bpt"><float name="value" value="0.25"/></integrator>
  <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="4"/>
    <integer name="height" value="4"/></film></sensor>
  <shape type="sphere"/>
</scene>"""
'''


@pytest.fixture
def dummy_dir(tmp_path):
    (tmp_path / "bsblc_test_dummy.py").write_text(DUMMY_MODULE)
    return str(tmp_path)


def run_script(body: str, tmp: str, env_extra=None, dummy: bool = False,
               timeout: float = 120) -> subprocess.CompletedProcess:
    """Run ``body`` in a fresh interpreter; ``dummy`` adds the dummy integrator and SCENE_XML."""
    env = dict(os.environ, **(env_extra or {}))
    script = (PRELUDE.format(tmp=tmp) + (ADD_DUMMY + SCENE_XML if dummy else "")
              + textwrap.dedent(body))
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          env=env, timeout=timeout)


def check_ok(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, (f"rc={proc.returncode}\nstdout:\n{proc.stdout}\n"
                                  f"stderr:\n{proc.stderr}")
    return proc.stdout


def test_is_jit_variant():
    assert registry.is_jit_variant("llvm_ad_rgb")
    assert registry.is_jit_variant("cuda_ad_spectral")
    assert not registry.is_jit_variant("scalar_rgb")
    assert not registry.is_jit_variant(None)


def test_require_jit_variant_under_llvm():
    assert bsblc_mi.require_jit_variant() == mi.variant()
    assert mi.variant().startswith("llvm_ad_")


def test_table_rows_point_at_package_modules():
    assert set(registry.INTEGRATORS) >= {"lvc_bpt", "bslc_bpt"}
    for name in registry.available_integrators():
        assert name in registry.INTEGRATORS


def test_register_in_process(dummy_dir, monkeypatch):
    """register_integrators() makes the table's classes loadable by name under the variant."""
    monkeypatch.syspath_prepend(dummy_dir)
    monkeypatch.setitem(registry.INTEGRATORS, "dummy_bpt", ("bsblc_test_dummy", "DummyIntegrator"))
    names = registry.register_integrators()
    assert "dummy_bpt" in names
    integrator = mi.load_dict({"type": "dummy_bpt", "value": 0.125})
    assert type(integrator).__name__ == "DummyIntegrator"
    assert isinstance(integrator, mi.SamplingIntegrator)
    scene = mi.load_dict({"type": "scene", "shape": {"type": "sphere"},
                          "sensor": {"type": "perspective",
                                     "film": {"type": "hdrfilm", "width": 4, "height": 4}}})
    image = np.asarray(mi.render(scene, integrator=integrator, spp=1))
    if mi.is_rgb:
        np.testing.assert_array_equal(image, np.full((4, 4, 3), 0.125, dtype=np.float32))
    else:  # a constant spectrum seen through random wavelengths: noisy RGB
        assert abs(image.mean() - 0.125) < 0.05


def test_missing_module_is_skipped(monkeypatch):
    monkeypatch.setitem(registry.INTEGRATORS, "nope_bpt", ("bsblc_mi.no_such_module", "X"))
    assert "nope_bpt" not in registry.available_integrators()
    assert "nope_bpt" not in registry.register_integrators()


def test_import_before_variant_then_switch_variants(dummy_dir):
    """Import before set_variant registers nothing; each set_variant (re-)registers, and the class
    is rebuilt on the new variant's SamplingIntegrator (llvm_ad_rgb <-> llvm_ad_spectral)."""
    out = check_ok(run_script('''
    assert mi.variant() is None
    assert registry.register_integrators() == []
    sys.modules["bsblc_mi._test_helper"] = type(sys)("bsblc_mi._test_helper")  # a stale helper
    bases = {}
    for variant in ["llvm_ad_rgb", "llvm_ad_spectral", "llvm_ad_rgb"]:
        mi.set_variant(variant)
        scene = mi.load_string(SCENE_XML)          # <integrator type="dummy_bpt"> from XML
        integ = scene.integrator()
        assert type(integ).__name__ == "DummyIntegrator", type(integ)
        assert isinstance(integ, mi.SamplingIntegrator)
        assert integ.variant_name() == variant, integ.variant_name()
        image = np.asarray(mi.render(scene, spp=1))
        if variant.endswith("_rgb"):   # spectral: a constant spectrum gives noisy RGB
            assert np.allclose(image, 0.25), image
        else:
            assert np.all(np.isfinite(image)) and 0.1 < image.mean() < 0.5, image.mean()
        bases[variant] = mi.SamplingIntegrator
        print(variant, "ok", image.shape)
    assert "bsblc_mi._test_helper" not in sys.modules  # purged on the variant change
    print("done")
    ''', dummy_dir, dummy=True))
    assert out.count(" ok ") == 3 and "done" in out


def test_package_integrators_follow_the_variant(dummy_dir):
    """The real integrators (those whose module exists) register for each variant in turn."""
    if not registry.available_integrators():
        pytest.skip("no integrator module yet")
    out = check_ok(run_script('''
    import bsblc_mi
    classes = {}
    for variant in ["llvm_ad_rgb", "llvm_ad_spectral"]:
        mi.set_variant(variant)
        for name in bsblc_mi.available_integrators():
            integ = mi.load_dict({"type": name})
            assert isinstance(integ, mi.SamplingIntegrator), (name, variant)
            assert integ.variant_name() == variant
            classes.setdefault(name, []).append(type(integ))
    for name, (rgb, spectral) in classes.items():
        assert rgb is not spectral and rgb.__name__ == spectral.__name__
        print("OK", name)
    ''', dummy_dir))
    assert out.count("OK ") == len(registry.available_integrators())


def test_scalar_variant_at_import_raises(dummy_dir):
    proc = run_script('''
    mi.set_variant("scalar_rgb")
    try:
        import bsblc_mi
    except ValueError as e:
        print("RAISED", type(e).__name__, e)
    ''', dummy_dir)
    out = check_ok(proc)
    assert "RAISED UnsupportedVariantError" in out
    assert "scalar_rgb" in out and "llvm_ad_" in out and "cuda_ad_" in out


@pytest.mark.parametrize("variant, message", [
    ("scalar_rgb", "does not support the variant 'scalar_rgb'"),
    # the integrators carry unpolarized radiance: a render failed inside Dr.Jit before
    ("llvm_ad_mono_polarized", "does not support the polarized variant 'llvm_ad_mono_polarized'"),
])
def test_unsupported_variant_after_import(dummy_dir, variant, message):
    """After import, switching to an unsupported variant does not break mi.set_variant;
    instantiating the integrator (from a dict or XML, or directly) then raises the clear error
    that names the usable variants."""
    out = check_ok(run_script(f'''
    mi.set_variant("{variant}")                   # must not raise
    try:
        mi.load_dict({{"type": "dummy_bpt"}})
    except RuntimeError as e:
        print("LOAD", "UnsupportedVariantError" in str(e), "llvm_ad_rgb" in str(e))
    try:
        bsblc_mi.require_jit_variant()
    except bsblc_mi.UnsupportedVariantError as e:
        print("REQUIRE", e)
    mi.set_variant("llvm_ad_rgb")                  # usable again afterwards
    print("BACK", type(mi.load_string(SCENE_XML).integrator()).__name__)
    ''', dummy_dir, dummy=True))
    assert "LOAD True True" in out
    assert f"REQUIRE bsblc_mi {message}" in out
    assert "BACK DummyIntegrator" in out


@pytest.mark.parametrize("version, expected", [
    ((15, 0, 6), "libLLVM 15.0.6"), ((-1, -1, -1), "could not load libLLVM")])
def test_llvm_problem_messages(monkeypatch, version, expected):
    monkeypatch.setattr(_llvm.dr.detail, "llvm_version", lambda: version)
    problem = _llvm.llvm_problem()
    assert expected in problem
    assert "apt-get install libllvm19" in problem and "DRJIT_LIBLLVM_PATH" in problem
    with pytest.raises(bsblc_mi.UnusableLLVMError, match="libllvm19"):
        _llvm.check_llvm()
    with pytest.raises(bsblc_mi.UnusableLLVMError):
        bsblc_mi.require_jit_variant()


def test_llvm_ok_here():
    version = _llvm.llvm_version()
    assert version is not None and version[0] >= _llvm.MIN_LLVM_MAJOR
    assert _llvm.llvm_problem() is None


needs_llvm15 = pytest.mark.skipif(not os.path.exists(LIBLLVM15),
                                  reason=f"{LIBLLVM15} not installed")


@needs_llvm15
def test_llvm15_import_after_variant_gives_message(dummy_dir):
    """With LLVM 15 a kernel aborts the process (exit 134); importing bsblc_mi must raise first."""
    proc = run_script('''
    mi.set_variant("llvm_ad_rgb")
    try:
        import bsblc_mi
    except RuntimeError as e:
        print("RAISED", type(e).__name__, e)
    ''', dummy_dir, {"DRJIT_LIBLLVM_PATH": LIBLLVM15})
    out = check_ok(proc)
    assert "RAISED UnusableLLVMError" in out and "15.0.6" in out
    assert "apt-get install libllvm19" in out and "DRJIT_LIBLLVM_PATH" in out


@needs_llvm15
def test_llvm15_variant_after_import_warns_and_stand_ins_raise(dummy_dir):
    proc = run_script('''
    mi.set_variant("llvm_ad_rgb")                  # logs a warning, must not raise
    try:
        mi.load_dict({"type": "dummy_bpt"})
    except RuntimeError as e:
        print("LOAD", "UnusableLLVMError" in str(e))
    try:
        bsblc_mi.require_jit_variant()
    except bsblc_mi.UnusableLLVMError as e:
        print("REQUIRE ok")
    ''', dummy_dir, {"DRJIT_LIBLLVM_PATH": LIBLLVM15}, dummy=True)
    out = check_ok(proc)
    assert "LOAD True" in out and "REQUIRE ok" in out
    assert "libllvm19" in proc.stdout + proc.stderr  # the warning the variant callback logged
