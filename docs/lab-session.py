# %% [markdown]
# # A lab session with shimmylab
#
# Plain Python in notebook cells (`# %%`: VS Code, Jupytext and Spyder run them one by one). It connects to a
# running `shimmylab serve`, uploads a scanning-vibrometer scan (two spots per run: a lateral one and a torsion
# one), calibrates two coefficients on it, predicts over a grid of strut lengths into a DataFrame and plots it
# with pandas / matplotlib into `lab-session.png`. Set `SHIMMYLAB_URL` (default http://127.0.0.1:8000) and
# `SHIMMYLAB_API_KEY` (an uploader key). Units: SI, in the column names (`speed_m_s`, see docs/python.md).
# The test suite runs this file against a real server (`tests/test_docs_python.py`).

# %%
import os
from pathlib import Path

import matplotlib

matplotlib.use(os.environ.get("MPLBACKEND", "Agg"))
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from service.bootstrap import BENCH_DIR  # noqa: E402
from service.client import Client  # noqa: E402

lab = Client(os.environ.get("SHIMMYLAB_URL", "http://127.0.0.1:8000"))
print(lab.url, [g.name for g in lab.gears().items])

# %% [markdown]
# ## Upload the scan
#
# Three runs of the bundled (synthetic) scan at 10 m/s, one per strut length. Each file holds the spots'
# geometry, so the server maps its records to a lateral and a torsion channel by itself.

# %%
SCAN = Path(BENCH_DIR) / "scan"
uploaded = []
for label, length in (("H1-V10", 0.17), ("H2-V10", 0.14), ("H3-V10", 0.11)):
    run = lab.upload(SCAN / f"{label}.uff", {"gear": "bench-uav", "strut_outer_length": length, "speed": 10.0},
                     progress=lambda sent, total: None)
    uploaded.append(run.run_id)
    print(f"{label}: run {run.run_id} ({'new' if run.created else 'stored before'}), {run.channel_rule}")
channels = pd.concat([lab.run(i).to_frame() for i in uploaded], ignore_index=True)
channels[["run_id", "strut_outer_length_m", "channel", "role", "position_m", "frequency_Hz", "amplitude_m_s"]]

# %% [markdown]
# ## Calibrate
#
# Fit k_lambda and c_theta on the three runs (a job on the server; `wait()` polls it).

# %%
job = lab.calibrate("bench-uav", vary=["k_lambda", "c_theta"], runs=uploaded)
cal = job.wait(timeout=300)
print(f"calibration {cal.id}: reduced chi-square {cal.redchi:.3g}")
cal.to_frame("coefficients")

# %% [markdown]
# ## Predict over a strut-length grid
#
# The predicted dominant frequency and amplitude (± 1 σ from the calibration) and the damping of the
# torsional mode at 12 m/s, from the shortest to the longest strut of the gear's envelope.

# %%
SPEED = 12.0
LENGTHS = np.linspace(0.11, 0.17, 5)
grid = lab.predict_grid("bench-uav", strut_outer_length=LENGTHS, speed=[SPEED], calibration=cal.id).to_frame()
grid[["strut_outer_length_m", "stable", "frequency_Hz", "frequency_std_Hz", "amplitude_m_s",
      "torsional_damping_ratio"]]

# %%
fig, (ax_f, ax_z) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
ax_f.errorbar(grid["strut_outer_length_m"], grid["frequency_Hz"], yerr=grid["frequency_std_Hz"], marker="o")
ax_f.set(xlabel="strut outer length L1 [m]", ylabel="predicted f_d [Hz]", title=f"V = {SPEED} m/s")
grid.plot(x="strut_outer_length_m", y="torsional_damping_ratio", marker="o", ax=ax_z, legend=False)
ax_z.set(xlabel="strut outer length L1 [m]", ylabel="torsional damping ratio [-]",
         title=f"calibration {cal.id}")
FIGURE = Path("lab-session.png").resolve()
fig.savefig(FIGURE, dpi=100)
plt.close(fig)
print(FIGURE)

# %%
lab.close()
