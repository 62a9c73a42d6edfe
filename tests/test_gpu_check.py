"""scripts/gpu_check.py, the prepared device check (issue #17), run LLVM against LLVM: its
statistical test compares independent seeds (the test would fail on identical renders), and a
backend that cannot run fails the script."""
import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("gpu_check", ROOT / "scripts" / "gpu_check.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_check_passes_llvm_against_llvm(tmp_path):
    rc = _script().main(["--backend", "llvm", "--reference", "llvm", "--quick", "-o",
                         str(tmp_path)])
    res = json.loads((tmp_path / "gpu_check.json").read_text())
    assert rc == 0 and res["ok"], res
    assert set(res["checks"]) == {"statistics", "quadrature", "throughput", "imaging"}
    st = res["checks"]["statistics"]
    # independent seeds: a non-zero difference of the size the seed noise predicts
    assert 0.3 * st["transient_noise_l2"] < st["transient_l2"] < 1.5 * st["transient_noise_l2"]
    assert 0 < st["max_abs_z"] < 5
    assert res["checks"]["quadrature"]["rel_l2"] == {"flatland": 0.0, "extruded": 0.0}
    thr = res["checks"]["throughput"]["results"]
    assert all(v["vertices_per_s"] > 0 for v in thr.values())
    assert (tmp_path / "gpu_check.md").read_text().startswith("# Device check: llvm")


def test_an_unknown_backend_fails_the_script(tmp_path):
    rc = _script().main(["--backend", "nonsense", "--quick", "-o", str(tmp_path)])
    res = json.loads((tmp_path / "gpu_check.json").read_text())
    assert rc == 1 and not res["ok"]
    assert "nonsense" in res["checks"]["backend"]["error"]
