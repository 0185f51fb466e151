"""Writes notebooks/07_pair_trajectories.ipynb (run: python notebooks/src/make_pair_trajectories.py)."""
import nbformat as nbf

cells = [
    nbf.v4.new_markdown_cell(
        "# Relative trajectories of two spheres (Saintillan 2008; Park & Saintillan 2010)\n\n"
        "Two ideally polarizable spheres in a uniform field along z move relative to each other with\n"
        "V = U_b - U_a = [A cos^2 th + B sin^2 th] R_hat + C sin th cos th th_hat, where A, B, C are the\n"
        "exact two-sphere functions of `dipjax.nearfield` (twin multipole solutions, tabulated to R = 2.001,\n"
        "far-field series beyond the tables). Because V depends only on R = x_b - x_a, the trajectories of\n"
        "R in the (x, z) plane are the streamlines of this field. Units: lengths a, times eta/(eps E0^2).\n\n"
        "Far field (PHYSICS-NOTES): ICEP A = -(9/8) l^2 < 0 (aligned pairs attract), B = (9/16) l^2 > 0\n"
        "(side-by-side pairs repel), so pairs come in along the field and leave across it; DEP is weaker\n"
        "(O(l^4)) and of the same sign for A and B but with C < 0, which turns pairs towards the field and\n"
        "makes chains. Near contact the exact A vanishes like the gap (lubrication): the pairs do not touch\n"
        "under their own motion, they slide round each other (C)."),
    nbf.v4.new_code_cell(
        "import os\n"
        "import jax\n"
        "jax.config.update(\"jax_enable_x64\", True)\n"
        "import numpy as np\n"
        "import matplotlib.pyplot as plt\n"
        "from scipy.integrate import solve_ivp\n"
        "from dipjax import nearfield\n\n"
        "E = np.array([0.0, 0.0, 1.0])\n"
        "R_CLOSEST = 2.001  # closest separation of the two-sphere tables (gap 1e-3 a)\n\n"
        "def velocity(R, mechanisms):\n"
        "    \"\"\"Relative velocity V(R) (x, z components) summed over the mechanisms.\"\"\"\n"
        "    r3 = np.array([R[0], 0.0, R[1]])\n"
        "    v = sum(np.asarray(nearfield.relative_velocity(r3, E, m)) for m in mechanisms)\n"
        "    return np.array([v[0], v[2]])\n\n"
        "def trajectory(R0, mechanisms, t_end):\n"
        "    \"\"\"R(t) from R0 = (x, z) until t_end, or until it leaves R < 12 or reaches R_CLOSEST.\"\"\"\n"
        "    leave = lambda t, R: np.hypot(*R) - 12.0\n"
        "    leave.terminal = True\n"
        "    touch = lambda t, R: np.hypot(*R) - R_CLOSEST\n"
        "    touch.terminal = True\n"
        "    sol = solve_ivp(lambda t, R: velocity(R, mechanisms), (0.0, t_end), R0, events=(leave, touch),\n"
        "                    rtol=1e-9, atol=1e-11, dense_output=True)\n"
        "    t = np.linspace(0.0, sol.t[-1], 400)\n"
        "    return sol.sol(t), sol.t[-1], bool(sol.t_events[1].size)\n"),
    nbf.v4.new_code_cell(
        "# starts on a circle of radius 11.9, every 7.5 degrees; DEP is O(l^4), far slower than ICEP (O(l^2))\n"
        "angles = np.deg2rad(np.arange(3.75, 360.0, 7.5))\n"
        "starts = [11.9 * np.array([np.sin(a), np.cos(a)]) for a in angles]\n"
        "cases = {\"ICEP\": ((\"icep\",), 2e3), \"DEP\": ((\"dep\",), 2e6), \"DEP + ICEP\": ((\"dep\", \"icep\"), 2e3)}\n"
        "fig, axes = plt.subplots(1, 3, figsize=(11, 4.2), sharey=True)\n"
        "closest = {}\n"
        "for ax, (label, (mech, t_end)) in zip(axes, cases.items()):\n"
        "    closest[label] = []\n"
        "    for R0 in starts:\n"
        "        y, t_stop, touched = trajectory(R0, mech, t_end)\n"
        "        ax.plot(y[0], y[1], lw=0.8, color=\"C3\" if touched else \"C0\")\n"
        "        closest[label].append((float(np.min(np.hypot(y[0], y[1]))), touched, t_stop))\n"
        "    ax.add_patch(plt.Circle((0, 0), 2.0, color=\"0.6\"))\n"
        "    ax.set_aspect(\"equal\"); ax.set_xlim(-12, 12); ax.set_ylim(-12, 12)\n"
        "    ax.set_title(label); ax.set_xlabel(\"x / a\")\n"
        "axes[0].set_ylabel(\"z / a (field direction)\")\n"
        "fig.tight_layout()\n"
        "for label, c in closest.items():\n"
        "    n_touch = sum(t for _, t, _ in c)\n"
        "    print(f\"{label:10s} closest approach R_min = {min(r for r, _, _ in c):.4f}; \"\n"
        "          f\"{n_touch} of {len(c)} trajectories reach R = {R_CLOSEST} (red)\")\n"),
    nbf.v4.new_markdown_cell(
        "The grey disc is the excluded region R < 2 of the relative coordinate; red trajectories reach the\n"
        "tables' closest separation R = 2.001 (gap 1e-3 a), blue ones do not. Read the printed counts with the\n"
        "figure: they are what the code computed. Compare with Saintillan (2008) and Park & Saintillan (2010),\n"
        "whose pair trajectories show ICEP pairs drawn in along the field and expelled across it, and DEP pairs\n"
        "turning into the field direction. Below R = 2.001 the tables hold their end values, so the lubrication\n"
        "slow-down (A ~ -5.3 (R - 2) for ICEP) is not followed to the surface: a trajectory reaching R = 2.001\n"
        "would, in the exact problem, keep closing ever more slowly."),
]
nb = nbf.v4.new_notebook(cells=cells, metadata={"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                               "language": "python"}})
nbf.write(nb, "notebooks/07_pair_trajectories.ipynb")
