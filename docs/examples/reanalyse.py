# %% [markdown]
# # Reanalyse archived runs in Python
#
# Find runs in the run catalogue by what they are, open them, measure the object's pose in
# every frame, compare with the LMEE model and plot the paper's Fig. 9: the manipulation end
# points against the grasp angle, which the paper finds at about ±28 mm whatever the grasp
# force. This file opens as a notebook in Jupyter (jupytext) and VS Code (`# %%` cells); the
# test suite runs it as a script (tests/test_api.py) on a small catalogue.
#
# Runs recorded on the *simulated* rig (`rig_kind` sim) come from emulated CANopen drives and
# a rendered camera, driven by a physics model that is not the LMEE solver they are compared with.

# %%
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import lmee  # noqa: E402

CATALOG = os.environ.get("LMEE_CATALOG", "results/catalog.sqlite")   # lmee runs index DIR makes one
QUERY = os.environ.get("LMEE_EXAMPLE_QUERY", "state=complete plan=protocol").split()
FIGURE = os.environ.get("LMEE_EXAMPLE_FIGURE", "fig9-reanalysed.png")

# %% [markdown]
# ## Find the runs
# The filters are `lmee runs list`'s: `KEY=VALUE`, `KEY>=VALUE`, `KEY~GLOB`, `hand.L_mm<90`, ...

# %%
found = lmee.runs(*QUERY, catalog=CATALOG)
print(found[["run_id", "grasp_angle_deg", "rig", "rig_kind", "frames", "start_utc"]].to_string(index=False))

# %% [markdown]
# ## Open them and measure the object in every frame (exactly `lmee extract`'s table)

# %%
runs = {row.run_id: lmee.open_run(row.path) for row in found.itertuples()}
poses = {rid: run.poses() for rid, run in runs.items()}
angles = {rid: float(run.metadata["run"]["grasp_angle_deg"]) for rid, run in runs.items()}
steps = {float(run.metadata["run"]["protocol_step_deg"]) for run in runs.values()}
print({rid: f"{len(p)} frames, {int(p.ok.sum())} usable" for rid, p in poses.items()})

# %% [markdown]
# ## The LMEE model at the same grasp angles, and the end-point claim

# %%
params = lmee.load_params()
sims = {g: lmee.simulate(g, params=params, step_deg=min(steps)) for g in sorted(set(angles.values()))}
ends = lmee.endpoint_table(poses, sims, angles)
verdict = lmee.claim_verdict(ends)
print(verdict.reason)

# %% [markdown]
# ## Fig. 9: the manipulation end points against the grasp angle

# %%
manipulation = ends[ends.op.isin([2, 3, 4])]
fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
for side, colour in ((1, "tab:blue"), (-1, "tab:red")):
    exp = manipulation[manipulation.exp_x_mm * side > 0]
    ax.scatter(exp.grasp_angle_deg, exp.exp_x_mm, color=colour, label=f"experiment ({'left' if side < 0 else 'right'})")
    sim = manipulation[manipulation.sim_x_mm * side > 0].groupby("grasp_angle_deg").sim_x_mm.mean()
    ax.plot(sim.index, sim.values, color=colour, linestyle="--", marker="x", label="LMEE")
for y in (28, -28):
    ax.axhline(y, color="grey", linewidth=0.8, linestyle=":")
ax.set_xlabel("grasp angle (deg)")
ax.set_ylabel("end point x (mm)")
ax.set_title(f"End points: mean |x| {verdict.mean_abs_x_mm:.1f} mm ({'holds' if verdict.holds else 'does not hold'})")
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(FIGURE)
print(f"wrote {FIGURE}")
