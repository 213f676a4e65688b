"""Equal-time comparisons: method specs, seeds, references, reports and their files, bad input.

Everything renders the example Cornell box at 32x32 with Mitsuba's own ``path`` and ``ptracer``,
so the checks do not depend on the package's integrators; the oracles are Mitsuba renders and
metrics recomputed from the written files.
"""
import json
import os
import sys

import mitsuba as mi
import numpy as np
import pytest

import bsblc_mi  # noqa: F401  (registers the integrators)
from bsblc_mi import cli, compare as C, metrics as M
from bsblc_mi.render import read_exr, write_exr
from bsblc_mi.testing import bsblc_reference, equal_time  # noqa: F401  (fixtures)

SCENE = os.path.join(os.path.dirname(__file__), "..", "examples", "scenes", "cornell_box.xml")
DEFINES = {"res": 32, "max_depth": 5}
BUDGET = 0.3  # seconds per method and repeat: ~100 passes of 32x32 on a loaded 2-core machine


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.exr"
    return C.render_reference(SCENE, out, integrator="path", spp=32, spp_per_pass=8, defines=DEFINES)


@pytest.fixture(scope="module")
def comparison(reference, tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp")
    return C.compare(SCENE, "path,ptracer", BUDGET, reference.paths["image"], repeats=2, seed=1,
                     out_dir=out, defines=DEFINES)


# --- method specs, seeds, integrators ------------------------------------------------------------

def test_parse_methods():
    specs = C.parse_methods("path, bslc_bpt:bslc_c=0.5,max_depth=6,flag=true,mode=fast,ptracer")
    assert [s.type for s in specs] == ["path", "bslc_bpt", "ptracer"]
    assert specs[1].params == {"bslc_c": 0.5, "max_depth": 6, "flag": True, "mode": "fast"}
    assert isinstance(specs[1].params["max_depth"], int)
    assert specs[1].label == "bslc_bpt:bslc_c=0.5,max_depth=6,flag=true,mode=fast"
    assert C.parse_methods(["path", "path:max_depth=3"])[1].label == "path:max_depth=3"
    with pytest.raises(ValueError, match="listed twice"):
        C.parse_methods("path,path")
    with pytest.raises(ValueError, match="expected key=value"):
        C.parse_methods("path:max_depth")
    with pytest.raises(ValueError, match="bad method"):
        C.parse_methods("9path")
    with pytest.raises(ValueError, match="no method"):
        C.parse_methods(" , ")


def test_run_seeds_are_disjoint_blocks():
    seeds = sorted(C.run_seed(s, k) for s in range(C.MAX_SEED + 1) for k in range(C.STREAMS_PER_SEED))
    assert len(set(seeds)) == len(seeds)
    assert np.all(np.diff(seeds) == C.SEED_STRIDE)  # no block overlaps the next
    assert seeds[-1] + C.SEED_STRIDE == 2 ** 32    # and all fit Mitsuba's 32-bit seed
    with pytest.raises(ValueError, match="seed must be"):
        C.run_seed(C.MAX_SEED + 1, 0)


def test_build_integrator_inherits_max_depth():
    scene = C.load_scene(SCENE, DEFINES)
    assert C.scene_max_depth(scene) == 5
    _, params = C.build_integrator("path", scene)
    assert params == {"max_depth": 5}
    integ, params = C.build_integrator("path:max_depth=2", scene)
    assert params == {"max_depth": 2} and "max_depth = 2" in str(integ)
    _, params = C.build_integrator("direct", scene)  # has no max_depth: nothing inherited
    assert params == {}
    with pytest.raises(ValueError, match="unknown integrator 'nosuch'"):
        C.build_integrator("nosuch", scene)
    with pytest.raises(ValueError, match="bogus"):
        C.build_integrator("path:bogus=1", scene)
    with pytest.raises(ValueError, match="not an integrator"):
        C.build_integrator("sphere", scene)


# --- reference --------------------------------------------------------------------------------

def test_reference_halves_are_independent_and_combine(reference):
    a, b = reference.half_a, reference.half_b
    assert a.spp == b.spp == 16 and reference.spp == 32
    assert not set(a.seeds) & set(b.seeds)
    np.testing.assert_allclose(reference.image, (a.image + b.image) / 2, rtol=1e-6, atol=1e-7)
    for key in ("image", "half_a", "half_b"):
        img, meta = read_exr(reference.paths[key])
        assert img.shape == (32, 32, 3)
        assert float(meta[C.REFERENCE_RELMSE_KEY]) == pytest.approx(reference.relmse_estimate, rel=1e-5)
    np.testing.assert_array_equal(read_exr(reference.paths["half_a"])[0], a.image)
    # Independent noise: the halves' errors against a converged render are uncorrelated (with
    # shared seeds they would be identical, correlation 1). 3072 values: std of r ~ 0.018.
    truth = np.asarray(mi.render(C.load_scene(SCENE, DEFINES), spp=1024, seed=123456789))
    r = np.corrcoef((a.image - truth).ravel(), (b.image - truth).ravel())[0, 1]
    assert abs(r) < 0.1


def test_reference_relmse_estimate_matches_measured_error(reference):
    # Oracle: an independent 2048-spp Mitsuba render T (64x less noisy). The estimate targets
    # mean((C - T)^2 / (C^2 + eps)), the reference C's share of any relMSE measured against it
    # (see metrics.relmse_from_halves). On this scene the ratio estimate / measured stayed in
    # [0.88, 1.04] over 4 seeds; using (A - B)^2 without the factor 1/4 would give 4.
    truth = np.asarray(mi.render(C.load_scene(SCENE, DEFINES), spp=2048, seed=987654321))
    c = reference.image.astype(np.float64)
    measured = np.mean((c - truth) ** 2 / (c * c + M.DEFAULT_EPS))
    assert reference.relmse_estimate == pytest.approx(measured, rel=0.25)


def test_reference_arguments():
    with pytest.raises(ValueError, match="exactly one of spp and time_budget"):
        C.render_reference(SCENE, None, spp=8, time_budget=1.0)
    with pytest.raises(ValueError, match="spp >= 2"):
        C.render_reference(SCENE, None, spp=1)
    with pytest.raises(FileNotFoundError, match="no such scene"):
        C.render_reference("missing.xml", None, spp=4)


def test_reference_time_budget_splits_time(tmp_path):
    ref = C.render_reference(SCENE, tmp_path / "t.exr", time_budget=0.4, spp_per_pass=4,
                             defines=DEFINES)
    assert ref.half_a.spp > 0 and ref.half_b.spp > 0
    assert 0.4 <= ref.time_s < 2.0
    assert os.path.isfile(tmp_path / "t.half_b.exr")


# --- comparison ----------------------------------------------------------------------------------

def test_compare_writes_report_and_files(comparison, reference):
    files = comparison.files
    for key in ("report", "plot", "montage"):
        assert os.path.getsize(files[key]) > 1000
    report = json.load(open(files["report"]))
    assert report["time_budget_s"] == BUDGET and report["repeats"] == 2
    assert report["reference"]["relmse_estimate"] == pytest.approx(reference.relmse_estimate, rel=1e-5)
    assert list(report["methods"]) == ["path", "ptracer"]
    ref_image = read_exr(reference.paths["image"])[0]
    for label, entry in report["methods"].items():
        for key in ("time_s", "passes", "spp", "compile_s", "pass_s", "relmse", "relmse_trimmed",
                    "mape", "flip", "spread", "runs", "exr", "params"):
            assert key in entry, (label, key)
        assert set(entry["spread"]["relmse"]) == {"std", "min", "max"}
        assert entry["params"] == {"max_depth": 5}
        assert len(entry["runs"]) == 2
        assert entry["runs"][0]["seed"] != entry["runs"][1]["seed"]
        # Oracle: the metrics recomputed from the written EXR (the first repeat's image).
        image, meta = read_exr(entry["exr"])
        run = entry["runs"][0]
        assert int(meta["spp"]) == run["spp"]
        assert run["relmse"] == pytest.approx(M.relmse(image, ref_image), rel=1e-5)
        assert run["mape"] == pytest.approx(M.mape(image, ref_image), rel=1e-5)
        assert run["flip"] == pytest.approx(M.flip(image, ref_image), rel=1e-4)
        assert entry["relmse"] == pytest.approx(np.mean([r["relmse"] for r in entry["runs"]]))


def test_compare_is_equal_time(comparison):
    for res in comparison.methods.values():
        for run in res.runs:
            # Whole passes until the budget: overshoot below one pass (with slack for a busy CPU).
            assert BUDGET <= run.time_s < BUDGET + 10 * res.pass_s + 0.3
            assert run.spp == run.passes >= 2
            t, passes, err = map(np.array, zip(*run.curve))
            assert passes[0] == 1 and passes[-1] == run.passes
            assert np.all(np.diff(t) > 0) and np.all(np.diff(passes) > 0)
            assert t[-1] <= run.time_s
            assert err[-1] == pytest.approx(run.relmse)
            assert err[0] > err[-1]  # the error falls as passes accumulate


def test_equal_time_comparison_helper(reference):
    result = C.equal_time_comparison(SCENE, ["path:max_depth=1", "path"], 0.2,
                                     reference.paths["image"], defines=DEFINES)
    assert set(result) == {"path:max_depth=1", "path"}
    # max_depth=1 sees only emitters: its image is black but for the light, a huge error that
    # no amount of noise explains.
    assert result["path"].relmse < 0.5 * result["path:max_depth=1"].relmse
    assert result["path"].exr is None  # no out_dir: nothing written
    assert result["path"].spread("relmse")["std"] == 0.0


def test_markdown_table(comparison):
    table = C.markdown_table(comparison.report)
    lines = table.splitlines()
    assert len(lines) == 4 and "`path`" in lines[2] and "`ptracer`" in lines[3]
    assert "±" in lines[2]  # two repeats: spreads shown


def test_pick_crops_finds_planted_error():
    ref = np.ones((64, 64, 3), np.float32)
    img = ref.copy()
    img[40:48, 8:16] = 3.0
    img[4:12, 50:58] = 2.0
    crops = C.pick_crops(ref, [img], count=2, size=8)
    assert crops == [(8, 40, 8, 8), (50, 4, 8, 8)]


# --- bad input ---------------------------------------------------------------------------------

def test_reference_of_another_size(reference, tmp_path):
    with pytest.raises(ValueError, match=r"reference is 32x32 pixels but the scene renders 16x16"):
        C.compare(SCENE, "path", 0.1, reference.paths["image"], defines={**DEFINES, "res": 16})


def test_reference_of_another_channel_count(reference, tmp_path):
    rgba = np.concatenate([reference.image, np.ones_like(reference.image[..., :1])], axis=2)
    path = tmp_path / "rgba.exr"
    write_exr(path, rgba)
    with pytest.raises(ValueError, match="3 channels but the reference has 4"):
        C.compare(SCENE, "path", 0.1, path, defines=DEFINES)


def test_unknown_method_fails_before_rendering(reference):
    with pytest.raises(ValueError, match="unknown integrator 'nosuch'"):
        C.compare(SCENE, "path,nosuch", 0.1, reference.paths["image"], defines=DEFINES)


def test_budget_too_small(reference):
    with pytest.raises(ValueError, match="shorter than one pass of 'path'"):
        C.compare(SCENE, "path", 1e-6, reference.paths["image"], defines=DEFINES)
    with pytest.raises(ValueError, match="positive number of seconds"):
        C.compare(SCENE, "path", 0.0, reference.paths["image"], defines=DEFINES)
    with pytest.raises(ValueError, match="repeats"):
        C.compare(SCENE, "path", 0.1, reference.paths["image"], repeats=0, defines=DEFINES)


def test_cli_errors(reference, tmp_path, capsys):
    ref = reference.paths["image"]
    base = ["compare", SCENE, "--reference", ref, "--out", str(tmp_path), "-D", "res=16"]
    cases = [
        (base + ["--methods", "path", "--time", "0.1"], "reference is 32x32 pixels"),
        (base[:-1] + ["res=32", "--methods", "path,nosuch", "--time", "0.1"], "unknown integrator"),
        (base[:-1] + ["res=32", "--methods", "path", "--time", "0.000001"], "shorter than one pass"),
        (["compare", SCENE, "--reference", "missing.exr", "--out", str(tmp_path), "--methods",
          "path", "--time", "1"], "reference file not found"),
        (["reference", "missing.xml", "-o", str(tmp_path / "r.exr"), "--spp", "4"], "no such scene"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == cli.EXIT_USAGE, argv
        err = capsys.readouterr().err
        assert err.startswith("bsblc: error: ") and message in err, err
        assert "Traceback" not in err


def test_cli_reference_and_compare(tmp_path, capsys):
    ref = tmp_path / "ref.exr"
    assert cli.main(["reference", SCENE, "-o", str(ref), "--spp", "8", "--spp-per-pass", "4",
                     "-D", "res=32"]) == 0
    out = capsys.readouterr().out
    assert "estimated relMSE of the reference" in out
    assert os.path.isfile(tmp_path / "ref.half_a.exr")
    assert cli.main(["compare", SCENE, "--reference", str(ref), "--methods", "path:max_depth=3",
                     "--time", "0.15", "--no-flip", "--out", str(tmp_path / "o"), "-D", "res=32"]) == 0
    out = capsys.readouterr().out
    assert "| `path:max_depth=3` |" in out
    report = json.load(open(tmp_path / "o" / "report.json"))
    assert report["methods"]["path:max_depth=3"]["flip"] is None  # NaN -> null in strict JSON
    assert os.path.isfile(tmp_path / "o" / "path_max_depth_3.exr")


# --- the project's claim, at equal time (slow) ----------------------------------------------------

@pytest.mark.slow
@pytest.mark.xfail(strict=False, reason=(
    "since lvc_bpt's kernels are frozen (fourth session) an lvc_bpt pass at 48x48 costs about "
    "1/4 of a bslc_bpt pass, whose culling traversal is most of it (about 25 of 35 ms of "
    "kernels at 128x128): at equal time lvc_bpt had the lower trimmed relMSE (0.0038 against "
    "0.0052 +- 0.0014). README, Benchmarks; the traversal's cost is the open problem"))
def test_culling_beats_plain_light_vertex_cache(bsblc_reference, equal_time):
    if "bslc_bpt" not in bsblc_mi.available_integrators():
        pytest.skip("bslc_bpt is not in this installation")
    scene = os.path.join(os.path.dirname(SCENE), "glossy_caustic.xml")
    defines = {"res": 48, "alpha": 0.02}
    ref = bsblc_reference(scene, integrator="lvc_bpt", time_budget=90.0, spp_per_pass=4,
                          defines=defines)
    result = equal_time(scene, "lvc_bpt,bslc_bpt", 10.0, ref, repeats=2, defines=defines)
    # The talk's Fig. 1: culling the cache by the glossy lobe reduces the noise of caustics seen
    # in highly glossy surfaces at equal time. Trimmed, so that a single firefly decides nothing;
    # the spread over the repeats must not explain the gap.
    lvc, bslc = result["lvc_bpt"], result["bslc_bpt"]
    assert bslc.relmse_trimmed + bslc.spread("relmse_trimmed")["std"] < lvc.relmse_trimmed


def test_benchmark_script_quick(tmp_path, capsys, monkeypatch):
    # benchmarks/run_equal_time.py makes the README's tables: keep it runnable.
    import importlib.util
    path = os.path.join(os.path.dirname(SCENE), "..", "..", "benchmarks", "run_equal_time.py")
    spec = importlib.util.spec_from_file_location("run_equal_time", path)
    script = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "run_equal_time", script)  # dataclasses look it up there
    spec.loader.exec_module(script)
    assert script.main(["--quick", "--scenes", "cornell_box", "--methods", "path,direct",
                        "--no-flip", "--variant", mi.variant(), "--out", str(tmp_path)]) == 0
    table = open(tmp_path / "results.md").read()
    assert "### `cornell_box` (16x16" in table and "| `direct` |" in table
    assert "| `path` |" in capsys.readouterr().out  # the same sections go to stdout
