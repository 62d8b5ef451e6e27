"""The seed's Dragon experiment as a speed/accuracy sweep (data/sweep_seed_dragon.toml).

    python -m benchmarks.seed_sweep [DATA_DIR] [--device cuda:0] [--out DIR] [--config SWEEP.toml]

DATA_DIR, where given, is the folder the scene descriptions' ``$HBAO_WARP_DATA`` names (else the
library's data folder); ``--config`` another sweep, e.g. one over data/courtyard.toml, which
needs none.

Renders the full Stanford Dragon at 800x600 with directions x steps in {2, 4, 8, 16, 32}^2, both
formulations, blur on and off; times the AO + blur part of each frame (median of 20 frames,
CUDA events after warm-up) and scores it against one ray-traced reference. Writes the CSV, the
Pareto plot and the convergence plot under --out (rows already in the CSV are not redone), and
prints last: the Pareto frontier (time of AO + blur against the RMSE of the delivered image), the
seed's 8x8 and 16x16 cases for both formulations with the split/horizon time ratio, and the error
decomposition of 8x8 (sampling against screen-space error, blur off).
"""

import os
from pathlib import Path

from benchmarks.common import base_parser, describe_device, pick_device, print_table

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "data" / "sweep_seed_dragon.toml"


def main():
    p = base_parser(__doc__, mesh=None, timing=False, json_out=False)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "seed_sweep", help="output folder")
    p.add_argument("--config", type=Path, default=CONFIG, help="sweep TOML (default data/sweep_seed_dragon.toml)")
    args = p.parse_args()
    if args.data_dir is not None:
        os.environ["HBAO_WARP_DATA"] = str(args.data_dir.resolve())

    from hbao_warp import figures
    from hbao_warp.sweep import load_sweep_config, pareto, sweep

    dev = pick_device(args.device)
    cfg = load_sweep_config(args.config, out_csv=args.out / "sweep_seed_dragon.csv")
    options = dict(cfg.options)
    if not dev.is_cuda:  # the CPU is far too slow for 20 frames of 100 configurations at 800x600
        options["repeats"] = 3
    rows = sweep(cfg.scenes, cfg.grid, cfg.output, device=dev, **options)
    frontier = pareto(rows, x="ms_total", y="rmse_blurred")
    png = figures.savefig(figures.pareto_plot(rows, frontier, x="ms_total", y="rmse_blurred"), cfg.pareto_png)
    conv = figures.savefig(figures.convergence_plot([r for r in rows if not r["blur"]], y="rmse"),
                           args.out / "sweep_seed_dragon_convergence.png")
    failed = [r for r in rows if r["error"]]

    def label(r):
        return f"{r['formulation']} {r['directions']}x{r['steps']}" + (" blur" if r["blur"] else "")

    scene = rows[0]["scene"] if rows else "?"
    print(f"\ndevice: {describe_device(dev)}")
    print(f"scene {scene} {rows[0]['width']}x{rows[0]['height']}, radius {rows[0]['radius']:.4g} "
          f"({rows[0]['radius_fraction']:.3g} of the width); reference {rows[0]['ref_samples']} rays/pixel, "
          f"mean stderr {rows[0]['ref_stderr_mean']:.4f}; {len(rows)} configurations, {len(failed)} failed")
    for r in failed:
        print(f"  failed: {label(r)}: {r['error']}")
    print(f"wrote {cfg.output}\nwrote {png}\nwrote {conv}")
    print("ms_total = AO + blur, median of the timed frames; rmse_blurred = error of the delivered image "
          "(the raw one when blur is off)")

    print_table(
        "Pareto frontier (ms_total against rmse_blurred)",
        [{"config": label(r), "ms_total": r["ms_total"], "rmse_blurred": r["rmse_blurred"], "ssim_blurred": r["ssim_blurred"]}
         for r in frontier],
        ["config", "ms_total", "rmse_blurred", "ssim_blurred"],
    )

    by = {(r["formulation"], r["directions"], r["steps"], r["blur"]): r for r in rows if not r["error"]}
    seed_rows = []
    for n, seed_ms in ((8, 7.9), (16, 26.9)):
        h, s = by.get(("horizon", n, n, False)), by.get(("split", n, n, False))
        if h and s:
            seed_rows.append({"case": f"{n}x{n}, blur off", "horizon_ms": h["ms_ao"], "split_ms": s["ms_ao"],
                              "split/horizon": s["ms_ao"] / h["ms_ao"], "horizon_rmse": h["rmse"],
                              "split_rmse": s["rmse"], "seed_split_ms_2008": seed_ms})
    print_table("the seed's cases: AO pass time and raw RMSE (the seed reports split at 7.9 / 26.9 ms on a 2008 GPU, "
                "and the horizon formulation 1.5x faster)", seed_rows,
                ["case", "horizon_ms", "split_ms", "split/horizon", "horizon_rmse", "split_rmse", "seed_split_ms_2008"])

    decomposition = []
    for formulation in ("horizon", "split"):
        r = by.get((formulation, 8, 8, False))
        if r:
            decomposition.append({"config": label(r), "total_rmse": r["rmse"], "sampling": r["sampling_error"],
                                  "screen_space": r["screen_space_error"],
                                  "sampling_blurred": by.get((formulation, 8, 8, True), {}).get("sampling_error_blurred")})
    conv_d = cfg.options.get("converged_directions", 64)
    conv_s = cfg.options.get("converged_steps", 64)
    print_table(f"error decomposition of 8x8 (converged answer: {conv_d}x{conv_s}, no jitter, no blur; "
                "sampling_blurred: the blurred 8x8 against it)", decomposition,
                ["config", "total_rmse", "sampling", "screen_space", "sampling_blurred"])


if __name__ == "__main__":
    main()
