"""The MathWorks example's neural state-space model on lagged states, and its state estimators.

As in the MathWorks example: decimate the 5 ms data 2x more, normalise with the estimation
statistics, use 7 output lags and 7 input lags as 14 measured states (``getreg`` of a template
nonlinear ARX model), with the measured speed as the 15th output; train ``x+ = x + N(x, u)`` (one
sigmoid hidden layer of 14 units) and an output network (one sigmoid unit) with Adam on four
overlapping 300-sample segments, the last one held out for validation. The model is output-error;
the process noise of the estimators is the covariance of simulated minus measured states (the
MathWorks example's ``XCov``).

The MathWorks example trains for 1500 epochs (25 minutes in MATLAB); here they take seconds (all
epochs run in a few compiled calls).

Run:  python examples/04_neural_state_space.py [OUTPUT_FOLDER]      (default ./example-output)
"""

import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

import nlid

EPOCHS = 1500  # as the MathWorks example (MATLAB: 25 minutes)
N_PARTICLES = 1000

out = Path(sys.argv[1] if len(sys.argv) > 1 else "example-output")
out.mkdir(parents=True, exist_ok=True)
t_start = time.perf_counter()

est, val = nlid.datasets.robot_arm()
est, val = est.resample(1, 10), val.resample(1, 10)

# --- state data: decimate 2x, normalise, lagged outputs and inputs as states
e2, v2 = est.resample(1, 2), val.resample(1, 2)
e2n, norm = e2.normalize()  # mean/std of the estimation data ...
v2n = norm.apply(v2)        # ... applied to the validation data too
XY = nlid.lagged_states(e2n, 7, 7)   # 14 states + the measured output; first 7 samples dropped
XYv = nlid.lagged_states(v2n, 7, 7)
nx = XY.ny - 1
print(f"{nx} states: {', '.join(XY.output_names[:nx])}")

# four 300-sample segments with 20 samples overlap, as four experiments
segments = [XY[start:start + 300] for start in range(0, 4 * 280, 280)]
data = nlid.merge(*segments)

# --- identification
model = nlid.NeuralStateSpace(
    nx=nx, nu=1, ny=nx + 1, Ts=XY.Ts,
    state_network=nlid.MLP([nx], activation="sigmoid", weights_init="glorot"),
    output_network=nlid.MLP([1], activation="sigmoid", weights_init="ones"),
    key=5, state_names=XY.output_names[:nx], output_names=XY.output_names,
    input_names=XY.input_names, name="nss")
nss = nlid.nlssest(data, model, epochs=EPOCHS, learning_rate=0.02, batch_size=300,
                   validate_last_experiment=True, key=5)
print(nss)

# --- judging it: simulation of the whole estimation and validation records
out_ch = XY.ny - 1  # the 15th output: the measured speed (normalised)
for label, d in (("estimation", XY), ("validation", XYv)):
    c = nlid.compare(d, nss)
    print(f"{label}: fit of the speed {c.fits['nss'][0, out_ch]:.2f} %")
sim = nlid.compare(XYv, nss)
fig, ax = plt.subplots(figsize=(9, 3.2))
ax.plot(XYv.time, XYv.y[:, out_ch], color="0.3", lw=1, label="measured (normalised)")
ax.plot(XYv.time, sim.outputs["nss"].y[:, out_ch], lw=1,
        label=f"model ({sim.fits['nss'][0, out_ch]:.2f} %)")
ax.set_xlabel("Time (s)")
ax.set_ylabel("Angular Velocity (normalised)")
ax.legend()
fig.tight_layout()
fig.savefig(out / "04_nss_compare.png", dpi=100)
plt.close(fig)

# --- the state estimators: Q from simulated minus measured states, R = noise variance
ss = nss.state_space(data=XY, x0=XYv.y[0, :nx])  # x0: the first measured state
print(f"\n{ss}")
filters = {
    "EKF": nlid.estimator(ss, "ekf"),
    "UKF": nlid.estimator(ss, "ukf"),
    # The 14 lagged states are measured too: bootstrap particles collapse onto one at each
    # correction, the linearised proposal with the regularisation kernel does not.
    "PF": nlid.estimator(ss, "pf", n_particles=N_PARTICLES, key=0, proposal="linearized",
                         regularization="auto"),
}
fig, axes = plt.subplots(len(filters), 1, figsize=(9, 7), sharex=True)
for ax, (label, filt) in zip(axes, filters.items(), strict=True):
    t0 = time.perf_counter()
    res = nlid.run_filter(filt, XYv, correct_every=10)
    dt = time.perf_counter() - t0
    fit = res.fit_percent[out_ch]
    print(f"{label}: 10-step-ahead fit of the speed {fit:.2f} %  ({XYv.N / dt:.0f} samples/s)")
    ax.plot(XYv.time, XYv.y[:, out_ch], color="0.3", lw=1, label="measured")
    ax.plot(XYv.time, res.outputs[:, out_ch], lw=1, label=f"{label} ({fit:.2f} %)")
    ax.set_ylabel("Speed (normalised)", fontsize=8)
    ax.legend(loc="upper right", fontsize=8)
axes[0].set_title("Neural state space: 10-step-ahead estimation (correct every 10th sample)")
axes[-1].set_xlabel("Time (s)")
fig.tight_layout()
fig.savefig(out / "04_nss_filters.png", dpi=100)
plt.close(fig)

# the MathWorks example's generateMATLABFunction: a NumPy-only module with f, h and their Jacobians
nss.export_python(out / "nss_functions.py")
print(f"\nExported {out / 'nss_functions.py'}; figures in {out}/ "
      f"({time.perf_counter() - t_start:.1f} s)")
