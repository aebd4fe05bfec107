"""Paper Figs. 3 and 4: memory coherence (section 4) against the incoherent memory and the formula."""

from __future__ import annotations

import torch
from hydra.utils import instantiate

from lazyq_torch.coherence import PAPER_FRACTIONS, coherence, incoherent_analytic
from lazyq_torch.experiments.common import Context, format_table, heatmap_figure, save_figure, write_csv, _pyplot
from lazyq_torch.experiments.lazy import get_memory

CLASSES = ("positive", "null", "negative")


def _matcher(ctx: Context):
    return instantiate(ctx.cfg.matcher)(seed=int(ctx.cfg.seed))


def measure(ctx: Context, memory, set_sizes: list[int]) -> dict[str, dict]:
    """Real, incoherent (measured) and analytic coherence tables of one memory."""
    fractions = memory.utility_fractions()
    return {
        "real": coherence(
            memory,
            set_sizes,
            incoherent=False,
            matcher=_matcher(ctx),
            seed=int(ctx.cfg.seed),
            action_weight=float(ctx.exp.action_weight),
            progress=ctx.progress,
        ),
        "incoherent": coherence(
            memory,
            set_sizes,
            incoherent=True,
            matcher=_matcher(ctx),
            seed=int(ctx.cfg.seed),
            action_weight=float(ctx.exp.action_weight),
            progress=ctx.progress,
        ),
        "analytic": incoherent_analytic(fractions["positive"], fractions["null"], fractions["negative"], set_sizes),
    }


def run_fig3(ctx: Context) -> dict:
    exp = ctx.exp
    set_sizes = [int(k) for k in exp.set_sizes]
    memory = get_memory(ctx, n_entries=int(exp.memory_size))
    tables = measure(ctx, memory, set_sizes)
    rows = [
        {"kind": kind, "k": k, "class": c, "fraction": table[c][i]}
        for kind, table in tables.items()
        for i, k in enumerate(table["k"])
        for c in CLASSES
    ]
    write_csv(ctx.out_dir / "results.csv", rows)
    ours = memory.utility_fractions()
    comparison = [{"class": c, "ours": ours[c], "paper": PAPER_FRACTIONS[c]} for c in CLASSES]
    write_csv(ctx.out_dir / "fractions.csv", comparison)
    for c in CLASSES:
        ctx.metrics[f"p_{c}"] = ours[c]
        ctx.metrics[f"coherence_gain/{c}_k{max(set_sizes)}"] = tables["real"][c][-1] - tables["incoherent"][c][-1]

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 5.2))
    colors = {"positive": "tab:green", "null": "tab:gray", "negative": "tab:red"}
    for c in CLASSES:
        ax.plot(set_sizes, tables["real"][c], "-o", color=colors[c], ms=3, label=f"{c}: memory")
        ax.plot(set_sizes, tables["incoherent"][c], ":", color=colors[c], label=f"{c}: incoherent (measured)")
        ax.plot(set_sizes, tables["analytic"][c], "x", color=colors[c], ms=5, label=f"{c}: analytic")
    ax.set_xlabel("size of the set of similar situations (k)")
    ax.set_ylabel("fraction of sets")
    ax.set_title(
        f"Fig. 3: coherence of a {len(memory)}-entry memory; p+/p0/p- = "
        f"{ours['positive']:.3f}/{ours['null']:.3f}/{ours['negative']:.3f} (paper 0.210/0.578/0.212)",
        fontsize=8,
    )
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.13))
    fig.tight_layout()
    save_figure(fig, ctx.out_dir / "fig3.png", ctx, "summary/fig3")
    ctx.log(format_table(comparison))
    table = [
        {"k": k, **{f"{kind}/{c}": tables[kind][c][i] for kind in ("real", "incoherent") for c in CLASSES}}
        for i, k in enumerate(set_sizes)
    ]
    ctx.log(format_table(table))
    return {"tables": tables}


def run_fig4(ctx: Context) -> dict:
    exp = ctx.exp
    set_sizes, sizes = [int(k) for k in exp.set_sizes], [int(n) for n in exp.memory_sizes]
    full = get_memory(ctx, n_entries=max(sizes), tag="memory")
    from tqdm.auto import tqdm

    rows = []
    for size in tqdm(sizes, desc="fig4 memory sizes", disable=not ctx.progress):
        tables = measure(ctx, full.truncate(size), set_sizes)
        for i, k in enumerate(set_sizes):
            for c in CLASSES:
                real, incoherent = tables["real"][c][i], tables["incoherent"][c][i]
                rows.append(
                    {
                        "memory_size": size,
                        "k": k,
                        "class": c,
                        "real": real,
                        "incoherent": incoherent,
                        "difference": real - incoherent,
                    }
                )
        ctx.log(f"fig4: memory {size} done")
    write_csv(ctx.out_dir / "results.csv", rows)
    grids = []
    for c in CLASSES:
        grid = torch.tensor(
            [
                [
                    next(r["difference"] for r in rows if r["memory_size"] == n and r["k"] == k and r["class"] == c)
                    for k in set_sizes
                ]
                for n in sizes
            ]
        )
        grids.append((f"Fig. 4: {c} (memory - incoherent)", grid))
        ctx.metrics[f"difference/{c}_max_size_k{max(set_sizes)}"] = float(grid[-1, -1])
    fig = heatmap_figure(
        grids, set_sizes, sizes, x_label="set size k", y_label="memory size", diverging=(True, True, True)
    )
    save_figure(fig, ctx.out_dir / "fig4.png", ctx, "summary/fig4")
    ctx.log(format_table([r for r in rows if r["k"] == max(set_sizes)]))
    return {"rows": rows}
