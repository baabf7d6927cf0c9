"""The reproduction's figures (matplotlib, imported when a figure is drawn): Figs. 2-3 and 10-11
(input bounds), 5-7 (margins) and the cost of decentralization."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cbf_marl.experiments.paper_setup import SCHEMES


def plot_bounds(runs: dict[str, dict], path: Path, title: str, ylim: float | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(runs), figsize=(5.5 * len(runs), 3.8), sharey=True)
    for ax, (scheme, run) in zip(np.atleast_1d(axes), runs.items(), strict=True):
        ax.plot(run["time"], run["upper"], color="tab:red", label="upper bound")
        ax.plot(run["time"], run["lower"], color="tab:blue", label="lower bound")
        crossed = ~run["feasible"]
        if crossed.any():
            ax.fill_between(
                run["time"], run["lower"], run["upper"], where=crossed, color="orange", alpha=0.4, label="no solution"
            )
        ax.set_title(f"{scheme}")
        ax.set_xlabel("time (s)")
        ax.grid(alpha=0.3)
        if ylim is not None:
            ax.set_ylim(-ylim, ylim)
    np.atleast_1d(axes)[0].set_ylabel("input bound of the centre robot")
    np.atleast_1d(axes)[0].legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cost(samples: dict, path: Path, every: int) -> None:
    """Per gamma, the distribution of the cost ratio of every scheme (empirical CDFs, log x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gammas = sorted({g for _, g in samples})
    schemes = [s for s in SCHEMES if any((s, g) in samples for g in gammas)]
    fig, axes = plt.subplots(1, len(gammas), figsize=(4.4 * len(gammas), 3.6), squeeze=False, sharey=True)
    for ax, gamma in zip(axes[0], gammas, strict=True):
        for colour, scheme in enumerate(schemes):  # one colour per scheme in every panel
            values = np.sort(samples.get((scheme, gamma), np.empty(0)))
            if values.size:
                ax.step(values, np.arange(1, values.size + 1) / values.size, where="post", label=scheme, lw=1.2,
                        color=f"C{colour}")  # fmt: skip
        ax.set_xscale("log")
        ax.axvline(1.0, color="black", lw=0.8)
        ax.set_title(f"gamma = {gamma:g}", fontsize=10)
        ax.set_xlabel("correction of the scheme / centralized")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("fraction of steps")
    handles = {h.get_label(): h for ax in axes[0] for h in ax.get_lines() if not h.get_label().startswith("_")}
    order = [s for s in schemes if s in handles]
    axes[0, -1].legend([handles[s] for s in order], order, fontsize=7, loc="lower right")
    fig.suptitle(f"Cost of decentralization, paper_2d, every {every}th step of every Table 3 episode")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


MARGIN_LABELS = {
    "centralized": ("min over pairs of (10)", "Centralized condition (10) with applied inputs (Figs. 5-7)"),
    "decentralized": (
        "min over robots, rows of b - a.u",
        "Each robot's decentralized constraint (42)/(17)/(44) with its applied input (the paper's Figs. 5-7)",
    ),
}


def plot_margins(margins: dict, path: Path, dt: float, kind: str = "centralized") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullLocator

    schemes = sorted({s for s, _ in margins}, key=SCHEMES.index)
    gammas = sorted({g for _, g in margins})
    width, height = 4 * len(gammas), 2.8 * len(schemes)
    fig, axes = plt.subplots(len(schemes), len(gammas), figsize=(width, height), sharex=True, squeeze=False)
    for r, scheme in enumerate(schemes):
        for c, gamma in enumerate(gammas):
            ax = axes[r, c]
            values = margins[(scheme, gamma)]
            t = np.arange(values.shape[1]) * dt
            ax.plot(t, values.T, lw=0.6, alpha=0.5)
            ax.axhline(0.0, color="black", lw=0.8)
            ax.set_yscale("symlog", linthresh=1e-3)
            ax.yaxis.set_minor_locator(NullLocator())  # symlog's 8 minor ticks a decade: most of the drawing time
            ax.set_title(f"{scheme}, gamma = {gamma:g}", fontsize=9, y=1.0)  # y given: no search for a place
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel(MARGIN_LABELS[kind][0], fontsize=8)
            if r == len(schemes) - 1:
                ax.set_xlabel("time (s)")
    fig.suptitle(f"{MARGIN_LABELS[kind][1]}, every trial overlaid", y=1 - 0.2 / height)
    # margins fixed in inches: tight_layout measures every tick label of the 24 panels, 40 % of the figure's time
    fig.subplots_adjust(left=0.8 / width, right=1 - 0.15 / width, bottom=0.5 / height, top=1 - 0.75 / height,
                        hspace=0.3, wspace=0.22)  # fmt: skip
    fig.savefig(path, dpi=110)
    plt.close(fig)
