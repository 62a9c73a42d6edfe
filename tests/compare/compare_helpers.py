"""Shared helpers of the compare tests."""
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

TINY = """
[study]
name = "tiny"
seeds = [0, 1]
[grid]
resolution = [24, 24]
extent = [0.1, 1.15, -0.6, 0.6]
[[scenes]]
name = "seg"
builtin = "Rotated segment"
[[scenes]]
name = "target"
family = "resolution_target"
separation_m = 0.3
[capture]
spads = 8
delta_t_m = 0.012
n_bins = 220
t_start_m = 2.8
samples = 2000
[sensor]
photons = ["none", 5e4]
jitter_ps = [0]
[[methods]]
name = "bp-phasor"
method = "backprojection"
filter = "phasor"
wavelength_m = 0.1
[[methods]]
method = "fk"
[[methods]]
name = "user"
method = "user_methods:phasor_bp"
wavelength_m = 0.1
"""


def subprocess_env():
    """Environment for child processes: this checkout and tests/compare importable."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(HERE), env.get("PYTHONPATH", "")])
    return env


def quality_rows(df):
    """The deterministic part of a results table (run time and memory dropped), sorted."""
    d = df[~df.metric.isin(["runtime_s", "peak_memory_mib"])]
    return d[["cell_id", "scene", "method", "sensor", "seed", "metric", "value",
              "status"]].sort_values(["cell_id", "metric"]).reset_index(drop=True)
