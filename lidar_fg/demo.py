"""The demo: the main job on an embedded default (a simulated rooftop scenario).

It runs every stage and prints where each output is: simulate -> stages a-c -> sync (factor graph, and the
paper's method for comparison) -> eval against the truth -> a Point-E-like tree injected into a copy of the
dataset -> detect (integrity tests) -> report.html -> eval of the detections against the attack truth.
"""

from __future__ import annotations

import time
from pathlib import Path

from lidar_fg.io.dataset import describe_dataset, load_dataset
from lidar_fg.io.outputs import write_summary


def _plot_stages(ref, init, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(ref.frames) // 2
    fig, ax = plt.subplots(figsize=(8, 8))
    ax.scatter(*ref.basemap.points[:, :2].T, s=0.2, c="0.75", label="static base map")
    for c in ref.clusters[k]:
        p = ref.frames[k].points[c.index]
        ax.scatter(*p[:, :2].T, s=3)
    for tr in ref.tracks:
        if len(tr.clusters) > 3:
            ax.plot(*tr.centroids[:, :2].T, "-", lw=0.8, c="k", alpha=0.5)
    ax.plot(*init.T_map_sensor[:, :2, 3].T, "r-", lw=2, zorder=5, label=f"target, initial pose ({init.method})")
    if init.rig is not None:
        ax.plot(*init.rig.centroids[:, :2].T, "b.", ms=3, label="rig seen by the reference")
    ax.plot(*ref.T_map_sensor[:2, 3], "k^", ms=10, label="reference scanner")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m, map frame)")
    ax.set_title(f"moving objects in reference frame {k} (coloured) and their tracks")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_demo(out: Path, frames: int = 60, seed: int = 1, echo=print) -> dict[str, Path]:
    """Simulate the default scenario into ``out/dataset`` and run the available stages on it."""
    from lidar_fg.metrics.pipeline import evaluate_initial_pose, evaluate_motion, evaluate_rig
    from lidar_fg.pipeline.run import PipelineConfig, build_reference_model, initialise_target
    from lidar_fg.sim import simulate

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    outputs: dict[str, Path] = {}
    t0 = time.perf_counter()
    echo(f"[demo] simulating the 'rooftop' scenario: {frames} target frames, seed {seed}")
    ds_path = simulate("rooftop", out=out / "dataset", frames=frames, seed=seed, preview=True, overwrite=True)
    outputs["dataset"] = ds_path
    outputs["preview"] = ds_path / "preview.png"
    echo(f"[demo] simulated in {time.perf_counter() - t0:.1f} s")
    ds = load_dataset(ds_path)
    echo(describe_dataset(ds))

    echo("[demo] stages a-c: preprocessing, base map, moving objects, rig, initial pose, cleaning")
    cfg = PipelineConfig()
    cfg.save(out / "config.json")
    outputs["config"] = out / "config.json"
    ref = build_reference_model(ds.reference, cfg, progress=True)
    init = initialise_target(ref, ds.target, cfg)
    stages = {
        "basemap": repr(ref.basemap),
        "motion_vs_truth": evaluate_motion(ds, ref),
        "rig_and_initial_pose_vs_truth": evaluate_rig(ds, ref, init) | evaluate_initial_pose(ds, ref, init),
        "timings_ms": ref.timings.summary() | init.timings.summary(),
    }
    outputs["stages"] = write_summary(out / "stages.json", stages)
    outputs["stages_figure"] = _plot_stages(ref, init, out / "stages.png")
    m, r = stages["motion_vs_truth"], stages["rig_and_initial_pose_vs_truth"]
    echo(
        f"[demo] moving points vs truth: precision {m['precision']:.3f}, recall {m['recall']:.3f}; "
        f"rig found in {r.get('rig_detection_rate', float('nan')):.0%} of frames it is visible in, "
        f"xy error median {r.get('rig_xy_error_median_m', float('nan')):.3f} m; "
        f"initial target position error median {r['init_t_error_median_m']:.2f} m"
    )
    from lidar_fg.metrics.evaluate import evaluate_run, format_eval
    from lidar_fg.sync import synchronise, write_outputs

    for method in ("fg", "paper"):
        echo(f"[demo] lidar-fg sync --mode offline --method {method}")
        run = synchronise(ds, mode="offline", method=method)
        paths = write_outputs(out / f"sync_{method}", run)
        outputs[f"sync_{method}"] = paths["sync"]
        echo(format_eval(evaluate_run(ds_path, out / f"sync_{method}")))
    from lidar_fg.attacks import attack_dataset
    from lidar_fg.integrity import detect, write_detect_outputs
    from lidar_fg.report import write_report

    a, b = frames // 3, 2 * frames // 3
    echo(f"[demo] lidar-fg attack: a 4096-point tree 12 m from the target in frames {a}..{b - 1}")
    att = attack_dataset(
        ds_path, out / "dataset_tree", [f"tree:start={a},end={b},distance=12"], seed=seed, overwrite=True
    )
    echo("[demo] lidar-fg detect (alpha = 0.01 per frame)")
    det = detect(load_dataset(att))
    write_detect_outputs(out / "detect_tree", det)
    outputs["integrity"] = out / "detect_tree" / "integrity.csv"
    outputs["report"] = write_report(out / "detect_tree", att)
    echo(format_eval(evaluate_run(att, out / "detect_tree")))
    write_summary(out / "outputs.json", {k: str(v) for k, v in outputs.items()})
    echo("[demo] outputs:")
    for k, v in outputs.items():
        echo(f"  {k:14s} {v}")
    return outputs
