"""``lidar-fg`` command line: thin commands over the library; errors map to exit codes here only.

Exit codes: 0 ok, 1 internal library error, 2 bad input data, 3 bad configuration, 130 interrupted.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from lidar_fg import __version__
from lidar_fg.errors import ConfigError, InputError, LidarFgError
from lidar_fg.io.paths import check_output, output_lock, read_marker_file

log = logging.getLogger("lidar_fg")
#: the ScenarioConfig fields that ``randomised`` and ``--vary-sensors`` draw per seed (lidar_fg.sim.randomised)
DRAWN_FIELDS = ("reference", "target", "clock", "gnss", "ahrs")
#: the simulator's scenarios, for the help text (lidar_fg.sim.SCENARIOS; a test checks they agree)
SCENARIO_NAMES = ("rooftop", "playground", "street", "randomised", "city")
OVERWRITE_HELP = "replace OUT when a previous run of this command wrote it (never another folder, never the source)"


# ------------------------------------------------------------------------------------------------ commands
def cmd_info(args: argparse.Namespace) -> int:
    from lidar_fg.io.dataset import describe_dataset, load_dataset

    print(describe_dataset(load_dataset(args.dataset)))
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from lidar_fg.io import importers

    src = Path(args.source)
    poses = args.T_world_sensor or []
    if args.cloud or args.gnss_topic or args.imu_topic or args.add:
        return _import_multi(args, src, poses)
    if len(poses) > 1:
        raise InputError("one --T-world-sensor FILE per single-scanner import (NAME=FILE goes with --cloud)")
    args.T_world_sensor = poses[0] if poses else None
    common = dict(
        scanner=args.scanner,
        role=args.role,
        model=args.model,
        clock=args.clock,
        pattern=args.pattern,
        rate_hz=args.rate_hz,
        T_world_sensor=_read_matrix(Path(args.T_world_sensor)) if args.T_world_sensor else None,
        frame_format=args.format,
        overwrite=args.overwrite,
    )
    if src.is_dir() and not _is_ros2_bag(src):
        out = importers.import_pcd_folder(src, Path(args.out), stamp_from=args.stamp_from, **common)
    else:
        out = importers.import_bag(src, Path(args.out), topic=args.topic, **common)
    print(f"wrote dataset {out}")
    return 0


def _import_multi(args: argparse.Namespace, src: Path, poses: list[str]) -> int:
    from lidar_fg.io.bag_dataset import CloudTopic, import_bag_dataset

    if not args.cloud:
        raise InputError("--gnss-topic / --imu-topic / --add go with --cloud NAME[:ROLE[:MODEL]]=TOPIC, one per "
                         "scanner")
    clouds = [CloudTopic.parse(c) for c in args.cloud]
    by_name = {c.scanner: c for c in clouds}
    for spec in poses:
        name, sep, file = spec.partition("=")
        if not sep or name not in by_name:
            raise InputError(f"--T-world-sensor {spec!r}: with --cloud, give NAME=FILE for one of {list(by_name)}")
        by_name[name].T_world_sensor = _read_matrix(Path(file))
    out = import_bag_dataset(src, Path(args.out), clouds, gnss_topic=args.gnss_topic, imu_topic=args.imu_topic,
                             nav_scanner=args.nav_scanner, crs=args.crs, gnss_sigma=args.gnss_sigma,
                             frame_format=args.format, overwrite=args.overwrite, add=args.add,
                             progress=not getattr(args, "quiet", False))
    print(f"{'added to' if args.add else 'wrote'} dataset {out}: scanners {[c.scanner for c in clouds]}")
    return 0


DATASET_OR_BAG = ("dataset folder, or a ROS 1/2 bag or MCAP file with --cloud (imported first into --dataset-out, "
                  "default OUT_dataset beside OUT)")


def _bag_topic_arguments(s: argparse.ArgumentParser, on_the_fly: bool = False) -> None:
    """The options that read several topics of one bag into one dataset (``import``; ``sync`` / ``detect`` given
    a bag instead of a dataset folder)."""
    g = s.add_argument_group("a bag instead of a dataset folder (imported into a dataset folder first)") if on_the_fly \
        else s
    if on_the_fly:
        g.add_argument("--dataset-out", metavar="DIR",
                       help="where the bag's dataset is written (default: OUT_dataset beside OUT; not inside OUT, "
                            "which must not hold its source)")
    g.add_argument("--T-world-sensor", dest="T_world_sensor", metavar="FILE", action="append",
                   help="text file with the 4x4 T_world_sensor (required for a reference); with --cloud: NAME=FILE")
    g.add_argument("--cloud", action="append", metavar="NAME[:ROLE[:MODEL]]=TOPIC",
                   help="several scanners from one bag, one --cloud each (e.g. car:target=/car/points)")
    g.add_argument("--gnss-topic", help="sensor_msgs/NavSatFix topic -> gnss.csv of the target (needs --crs)")
    g.add_argument("--imu-topic", help="sensor_msgs/Imu topic (orientation) -> ahrs.csv of the target")
    g.add_argument("--nav-scanner", help="the scanner the GNSS / IMU belong to (default: the only target)")
    g.add_argument("--crs", help="projected CRS of the dataset, e.g. EPSG:32650"
                   + ("" if on_the_fly else " (default with --add: the dataset's)"))
    g.add_argument("--gnss-sigma", type=float, default=1.0,
                   help="sigma (m) of fixes without a covariance (default 1.0)")


def _dataset_argument(args: argparse.Namespace) -> str:
    """The dataset folder ``sync`` / ``detect`` read: ``args.dataset`` itself, or, when it is a bag and ``--cloud``
    is given, the dataset imported from it into ``--dataset-out`` (default ``OUT_dataset`` beside ``OUT``). A folder
    there is replaced only when an earlier import of this same bag wrote it. The caller has checked ``--out`` against
    ``args.dataset`` and holds ``--out``'s lock; ``--dataset-out`` has none (the import refuses a folder that holds
    anything but a dataset), so two runs must not share one."""
    src = Path(args.dataset)
    if (src / "dataset.json").is_file() or not (src.is_file() or _is_ros2_bag(src)):
        given = [o for o, v in (("--cloud", args.cloud), ("--gnss-topic", args.gnss_topic),
                                ("--imu-topic", args.imu_topic), ("--T-world-sensor", args.T_world_sensor),
                                ("--nav-scanner", args.nav_scanner), ("--crs", args.crs),
                                ("--dataset-out", args.dataset_out)) if v]
        if given:
            raise InputError(f"{', '.join(given)} read a bag; this is not one (a dataset folder?)", src)
        return args.dataset
    if not args.cloud:
        raise InputError("a bag: give its point-cloud topics with --cloud NAME:ROLE[:MODEL]=TOPIC (one per scanner; "
                         "the reference's pose with --T-world-sensor NAME=FILE)", src)
    here = Path(args.out).resolve()
    out_dir = Path(args.dataset_out).resolve() if args.dataset_out else here.parent / f"{here.name}_dataset"
    if out_dir == here or here in out_dir.parents or out_dir in here.parents:
        raise InputError(f"--dataset-out {out_dir} and --out must lie beside each other (neither inside the other: "
                         "--out must not hold its source, and the import replaces its folder)", here)
    if out_dir.exists():
        previous = (read_marker_file(out_dir / "dataset.json") or {}).get("source", {})
        if Path(str(previous.get("path", ""))).resolve() != src.resolve():
            raise InputError("--dataset-out exists and was not imported from this bag; name another folder, or "
                             "remove it", out_dir)
    args.source, args.add, args.format, args.overwrite = src, False, "npz", out_dir.exists()
    args.out, out = str(out_dir), args.out
    try:
        _import_multi(args, src, args.T_world_sensor or [])
    finally:
        args.out = out
    return str(out_dir)


def _read_matrix(path: Path):
    import numpy as np

    from lidar_fg.errors import InputError

    try:
        T = np.loadtxt(path, dtype=float).reshape(4, 4)
    except (OSError, ValueError) as e:
        raise InputError(f"expected a 4x4 matrix of numbers ({e})", path) from None
    return T


def _is_ros2_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file() or any(path.glob("*.db3")) or any(path.glob("*.mcap"))


def cmd_simulate(args: argparse.Namespace) -> int:
    from lidar_fg.sim import ScenarioConfig, default_config, simulate

    cfg = ScenarioConfig.load(args.config) if args.config else default_config(args.scenario)
    if args.vary_sensors:
        cfg = cfg.replace(vary_sensors=True)
    if args.scenario == "randomised" or cfg.vary_sensors:  # these fields are drawn per seed: a --set would be lost
        drawn = [a for a in args.set if a.split("=", 1)[0].split(".", 1)[0] in DRAWN_FIELDS]
        if drawn:
            raise ConfigError(f"--set {drawn[0]}: {', '.join(DRAWN_FIELDS)} are drawn per seed here; set their "
                              "ranges under randomised.* instead (docs/simulator.md)")
    out = simulate(
        args.scenario,
        out=Path(args.out),
        frames=args.frames,
        seed=args.seed,
        attacks=tuple(args.attack),
        preview=args.preview,
        overwrite=args.overwrite,
        config=cfg.with_overrides(args.set),
        progress=not args.quiet,
    )
    print(f"wrote dataset {out}" + (f" and {out / 'preview.png'}" if args.preview else ""))
    if args.attack:
        _print_attacks(out)
    return 0


def cmd_attack(args: argparse.Namespace) -> int:
    from lidar_fg.attacks import attack_dataset

    out = attack_dataset(
        args.source, Path(args.out), args.attack, seed=args.seed, overwrite=args.overwrite, progress=not args.quiet
    )
    print(f"wrote dataset {out}")
    _print_attacks(out)
    return 0


def _print_attacks(out: Path) -> None:
    from lidar_fg.io.truth import read_truth

    af = read_truth(out / "truth").attack_frames()
    n = len(af["frame"])
    attacked = [a for a in af["attack"] if a != "none"]
    print(f"  {len(attacked)} of {n} target frames attacked (truth in {out / 'truth'})")
    for a in sorted(set(attacked)):
        ks = [int(f) for f, x in zip(af["frame"], af["attack"], strict=True) if x == a]
        print(f"  {a:24s} frames {ks[0]}..{ks[-1]} ({len(ks)})")


def _write_mcap(out: str, run, verdicts=None) -> Path:
    """OUT/results.mcap of a sync run (and its verdicts): poses, points as registered and rows, for Foxglove."""
    from lidar_fg.io.mcap_out import write_mcap
    from lidar_fg.io.paths import add_to_manifest

    points = [p.points_sensor for p in run.sequence.poses] if run.sequence is not None else None
    path = write_mcap(Path(out) / "results.mcap", run.rows, verdicts, points, run.dataset.target.name,
                      run.origin_world)
    add_to_manifest(out, [path])  # the run's manifest lists it with the rest of the run's outputs
    return path


def cmd_sync(args: argparse.Namespace) -> int:
    from lidar_fg.fleet import synchronise_targets, write_fleet_outputs
    from lidar_fg.io.dataset import load_dataset
    from lidar_fg.sync import SyncConfig

    cfg = SyncConfig.load(args.config) if args.config else SyncConfig()
    check_output(args.out, "sync", sources=(args.dataset,), must_be_empty=False)  # before the run, not after it
    with output_lock(args.out, "sync"):
        dataset = _dataset_argument(args)
        runs = synchronise_targets(load_dataset(dataset), mode=args.mode, method=args.method, cfg=cfg,
                                   targets=args.target, workers=args.workers, scheduler=args.scheduler,
                                   progress=not args.quiet, chunk_frames=args.chunk_frames,
                                   chunk_overlap=args.chunk_overlap, keep_details=args.mcap)  # mcap: the clouds
        paths = write_fleet_outputs(args.out, runs)
        if args.mcap:
            for name, run in runs.items():
                where = Path(args.out) / name if len(runs) > 1 else Path(args.out)
                paths[f"mcap ({name})" if len(runs) > 1 else "mcap"] = _write_mcap(where, run)
    for name, run in runs.items():
        s = run.summary()
        print(f"{name + ': ' if len(runs) > 1 else ''}{s['target_frames']} target frames: {s['status_counts']}")
    for k, v in paths.items():
        print(f"  {k:10s} {v}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from lidar_fg.metrics.evaluate import evaluate_run, format_eval

    res = evaluate_run(args.dataset, args.out)
    print(format_eval(res))
    print(f"  wrote {Path(args.out) / 'eval.json'}")
    return 0


def cmd_detect(args: argparse.Namespace) -> int:
    from lidar_fg.integrity import DetectConfig, detect, write_detect_outputs
    from lidar_fg.io.dataset import load_dataset

    cfg = DetectConfig.load(args.config) if args.config else DetectConfig()
    if args.alpha is not None:
        cfg = cfg.replace(integrity=cfg.integrity.replace(alpha=args.alpha))
    if args.mode:
        cfg = cfg.replace(mode=args.mode)
    check_output(args.out, "detect", sources=(args.dataset,), must_be_empty=False)  # before the run
    calibration = fitted_on = None
    if args.calibration:
        from lidar_fg.integrity.calibration import config_mismatch, load_calibration, rig_mismatch, rig_of

        calibration, fitted_on = load_calibration(args.calibration)  # before the run: a bad file fails fast
        if Path(calibration.source).resolve().parent == Path(args.out).resolve():
            raise InputError("the calibration lies in --out, which this run would overwrite; copy it elsewhere",
                             calibration.source)
    with output_lock(args.out, "detect"):
        args.dataset = _dataset_argument(args)  # a bag is imported first, under the run's lock
        ds = load_dataset(args.dataset)
        from lidar_fg.fleet import target_names

        names = target_names(ds, args.target)
        if len(names) > 1 and args.report:
            raise InputError("--report covers one target; add --target NAME (the targets: " + ", ".join(names) + ")")
        if calibration is not None:
            for n in names:
                for m in rig_mismatch(fitted_on, rig_of(ds.select(n))):
                    log.warning("calibration %s was fitted on another rig (%s of target '%s'): its nulls may not hold "
                                "here", calibration.source, m, n)
            changed = config_mismatch(fitted_on, cfg.to_dict())
            if changed:
                log.warning("calibration %s was fitted with another configuration of the tested statistics (%s%s): "
                            "its nulls may not hold for these", calibration.source, "; ".join(changed[:5]),
                            f"; and {len(changed) - 5} more" if len(changed) > 5 else "")
        if len(names) == 1:
            run = detect(ds.select(names[0]), cfg, progress=not args.quiet, calibration=calibration)
            paths = write_detect_outputs(args.out, run)
            if args.mcap:
                paths["mcap"] = _write_mcap(args.out, run.sync, run.rows)
            summaries = {names[0]: {"target_frames": len(run.rows), **run.summary()}}
        else:  # one target at a time on one reference model, each into OUT/<target>/
            from lidar_fg.fleet import detect_targets

            summaries = detect_targets(ds, args.out, cfg, names, calibration, progress=not args.quiet,
                                       after_write=(lambda where, r: _write_mcap(where, r.sync, r.rows)) if args.mcap
                                       else None)
            paths = {n: Path(args.out) / n for n in names} | {"summary": Path(args.out) / "summary.json"}
    for n, s in summaries.items():
        print(f"{n + ': ' if len(summaries) > 1 else ''}{s['target_frames']} target frames at family-wise alpha "
              f"{cfg.integrity.alpha}: {s['counts']}")
        cal = s.get("calibration", {})
        print("  nulls: " + ("fitted on this sequence (self-calibration)" if cal.get("source") == "self"
                             else str(cal.get("source")))
              + (f"; fitted here: {', '.join(cal['self_fitted'])}" if cal.get("self_fitted") else ""))
        print(f"  frames flagged by test: {s['frames_flagged_by_test']}")
    for k, v in paths.items():
        print(f"  {k:14s} {v}")
    if args.report:
        from lidar_fg.report import write_report

        print(f"  {'report':14s} {write_report(args.out, args.dataset)}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from lidar_fg.integrity import DetectConfig, fit_calibration
    from lidar_fg.integrity.calibration import save_calibration
    from lidar_fg.io.dataset import load_dataset
    from lidar_fg.io.paths import mark_output

    cfg = DetectConfig.load(args.config) if args.config else DetectConfig()
    if args.mode:
        cfg = cfg.replace(mode=args.mode)
    check_output(args.out, "calibrate", sources=(args.dataset,), must_be_empty=False)  # before the run
    with output_lock(args.out, "calibrate"):
        cal, fitted_on, _ = fit_calibration(load_dataset(args.dataset), cfg, progress=not args.quiet)
        path = save_calibration(args.out, cal, fitted_on)
        mark_output(args.out, "calibrate", files=[path])
    print(f"calibration from {fitted_on['frames']} frames of {args.dataset} "
          f"({fitted_on['flagged']} of {fitted_on['frames_with_verdict']} flagged by their own nulls "
          f"at alpha {fitted_on['alpha']})")
    print(f"  {'calibration':14s} {path}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from lidar_fg.report import write_report

    if not Path(args.out).is_dir():
        raise InputError("output folder not found", args.out)
    with output_lock(args.out, "report"):
        print(f"wrote {write_report(args.out, args.dataset)}")
    return 0


def _zenoh_config(args: argparse.Namespace):
    from lidar_fg.live.zenoh_ros2 import ZenohConfig

    return ZenohConfig(mode=args.zenoh_mode, connect=args.connect or [], listen=args.listen or [],
                       multicast_scouting=args.scout, domain_id=args.domain, points_topic=args.topic)


def cmd_live(args: argparse.Namespace) -> int:
    from lidar_fg.integrity import DetectConfig
    from lidar_fg.live.session import LiveSession, write_live_outputs
    from lidar_fg.live.zenoh_ros2 import ZenohBridge

    cfg = DetectConfig.load(args.config) if args.config else DetectConfig(mode="online")
    check_output(args.out, "live", sources=(args.dataset,), must_be_empty=False)  # before the reference is built
    with output_lock(args.out, "live"):
        session = LiveSession(args.dataset, cfg, calibration=args.calibration, target=args.target,
                              progress=not args.quiet)
        zcfg = _zenoh_config(args).replace(output_prefix=args.prefix)

        def show(r) -> None:
            row = r.row
            print(f"frame {row.frame:6d}  offset {1e3 * row.offset:9.2f} ms  sigma {1e3 * row.offset_sigma:8.2f} ms  "
                  f"{row.status:12s} {r.verdict.verdict:12s} {1e3 * r.seconds:6.0f} ms", flush=True)

        bridge = ZenohBridge(session, zcfg, mcap=Path(args.out) / "results.mcap", on_result=None if args.quiet
                             else show)
        print(f"listening on {bridge.points_key}; results on {bridge.pose_key} and {bridge.result_key}", flush=True)
        try:
            bridge.run(max_frames=args.frames, idle_timeout=args.idle_timeout)
        except KeyboardInterrupt:
            print("interrupted: writing what arrived", flush=True)
        finally:
            bridge.close()
            paths = write_live_outputs(args.out, bridge.results, cfg)
    print(f"{len(bridge.results)} frames")
    for k, v in {**paths, "mcap": Path(args.out) / "results.mcap"}.items():
        print(f"  {k:10s} {v}")
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    from lidar_fg.io.dataset import load_dataset
    from lidar_fg.live.zenoh_ros2 import publish_frames

    ds = load_dataset(args.dataset)
    rec = ds.recordings.get(args.scanner) if args.scanner else ds.target
    if rec is None:
        raise InputError(f"no scanner {args.scanner!r} (scanners: {list(ds.recordings)})", ds.root)
    frames = (rec[k] for k in range(min(len(rec), args.frames or len(rec))))
    n = publish_frames(frames, _zenoh_config(args), rate_hz=args.rate or None, frame_id=rec.name,
                       wait_s=args.wait)
    print(f"published {n} frames of '{rec.name}'")
    return 0


def _zenoh_args(s: argparse.ArgumentParser) -> None:
    s.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to, e.g. "
                   "tcp/127.0.0.1:7447 (repeatable)")
    s.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    s.add_argument("--zenoh-mode", default="peer", choices=["peer", "client"],
                   help="client: through a Zenoh router (rmw_zenoh's zenohd); default peer")
    s.add_argument("--scout", action="store_true", help="also find peers by multicast scouting")
    s.add_argument("--domain", type=int, default=0, help="ROS_DOMAIN_ID (default 0)")
    s.add_argument("--topic", default="points", help="the target's PointCloud2 topic (default points)")


def cmd_bench(args: argparse.Namespace) -> int:
    from lidar_fg.bench.runner import all_benchmarks, run

    if args.list:
        for name, b in all_benchmarks().items():
            print(f"{name:32s} {b.description}")
        return 0
    from lidar_fg.bench.seeds import parse_seeds

    seeds = parse_seeds(args.seeds) if args.seeds else ()
    modes = tuple(m.strip() for m in args.modes.split(",") if m.strip()) if args.modes else ()
    run(args.names or None, out=Path(args.out), quick=args.quick, seeds=seeds, frames=args.frames or 0, modes=modes)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from lidar_fg.demo import run_demo

    run_demo(Path(args.out), frames=args.frames, seed=args.seed)
    return 0


# ------------------------------------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lidar-fg", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"lidar_fg {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("info", help="summarise a dataset folder")
    s.add_argument("dataset")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("import", help="ROS 1/2 bag, MCAP or a folder of PCD files -> dataset folder")
    s.add_argument("source", help="bag file, ROS 2 bag folder, .mcap, or a folder of .pcd/.ply files")
    s.add_argument("--out", required=True, help="dataset folder to write")
    s.add_argument("--topic", help="PointCloud2 topic (default: the only one in the bag)")
    s.add_argument("--scanner", default="target", help="scanner name in the dataset (default: target)")
    s.add_argument("--role", default="target", choices=["reference", "target"])
    s.add_argument("--model", default="unknown")
    s.add_argument("--clock", default="ntp", choices=["gnss", "ntp", "free"])
    s.add_argument("--pattern", choices=["spinning", "non_repetitive"], help="default: inferred")
    s.add_argument("--rate-hz", type=float, help="default: from the median stamp spacing")
    _bag_topic_arguments(s)
    s.add_argument("--add", action="store_true", help="add the --cloud scanners to the existing dataset --out")
    s.add_argument("--format", default="npz", choices=["npz", "pcd", "ply", "bin", "las", "laz"])
    s.add_argument(
        "--stamp-from",
        default="auto",
        choices=["auto", "name", "field", "list"],
        help="frame folders: stamp from the file name, the per-point time field, or a list (KITTI timestamps.txt)",
    )
    s.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("simulate", help="simulate a multi-LiDAR scenario with ground truth")
    # not argparse choices: importing lidar_fg.sim for them cost every command 0.4 s; simulate() checks the name
    s.add_argument("scenario", metavar="SCENARIO", help=f"one of {', '.join(SCENARIO_NAMES)}")
    s.add_argument("--frames", type=int, default=300, help="target frames (default 300)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True)
    s.add_argument(
        "--attack", action="append", default=[], metavar="KIND[:key=value,...]", help="inject an attack (repeatable)"
    )
    s.add_argument("--preview", action="store_true", help="also save a bird's-eye preview.png")
    s.add_argument("--config", help="a ScenarioConfig JSON (default: the scenario's documented defaults)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config value, e.g. target.model=vlp16, clock.drift_ppm=[-100,100] (repeatable)")
    s.add_argument("--vary-sensors", action="store_true",
                   help="hand-built layout, with scanners, clock ranges and nav sigmas drawn per seed as 'randomised' "
                        "draws them")
    s.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("attack", help="copy a dataset folder and inject attacks into its target (truth in truth/)")
    s.add_argument("source", help="dataset folder (simulated or a real recording)")
    s.add_argument("--out", required=True, help="attacked copy to write")
    s.add_argument(
        "--attack",
        action="append",
        required=True,
        metavar="KIND[:key=value,...]",
        help="tree, fake_object, removal, replay, delay, freeze, drift, relocate (repeatable, applied "
        "in order; see docs/attacks.md)",
    )
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--overwrite", action="store_true", help=OVERWRITE_HELP)
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_attack)

    s = sub.add_parser("sync", help="synchronise every target against the reference: sync.csv, trajectory.tum, ...")
    s.add_argument("dataset", help=DATASET_OR_BAG)
    s.add_argument("--out", required=True)
    s.add_argument("--mode", default="offline", choices=["offline", "online"])
    s.add_argument("--method", default="fg", choices=["fg", "paper"], help="fg: factor graph; paper: the baseline")
    s.add_argument("--config", help="SyncConfig JSON (as saved in OUT/config.json); default: built-in defaults")
    s.add_argument("--mcap", action="store_true", help="also write OUT/results.mcap for Foxglove (docs/live.md)")
    s.add_argument("--target", action="append", metavar="NAME",
                   help="synchronise only this target (repeatable; default: every target of the dataset, each into "
                        "OUT/<target>/ when there are several)")
    par = s.add_mutually_exclusive_group()
    par.add_argument("--workers", type=int, metavar="N",
                     help="one task per target on a local Dask cluster of N worker processes (docs/scale.md)")
    par.add_argument("--scheduler", metavar="ADDRESS", help="one task per target on an existing Dask cluster "
                     "(e.g. tcp://host:8786); the dataset must lie at the same path on every worker")
    s.add_argument("--chunk-frames", type=int, default=0, metavar="N",
                   help="offline: smooth each target in chunks of N frames (one task each), stitched "
                        "(default 0: the whole recording at once)")
    s.add_argument("--chunk-overlap", type=int, metavar="M", help="frames shared by neighbouring chunks (default a "
                   "quarter of a chunk); each frame is taken from the chunk where it lies farthest from an end")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    _bag_topic_arguments(s, on_the_fly=True)
    s.set_defaults(func=cmd_sync)

    s = sub.add_parser("detect", help="integrity tests: integrity.csv, tests.csv, suspects.json (+ the sync outputs)")
    s.add_argument("dataset", help=DATASET_OR_BAG)
    s.add_argument("--out", required=True)
    s.add_argument("--alpha", type=float, help="family-wise false-alarm level per frame (default 0.01)")
    s.add_argument("--mode", choices=["offline", "online"], help="sync mode (default offline)")
    s.add_argument("--config", help="DetectConfig JSON (as saved in OUT/detect_config.json)")
    s.add_argument("--calibration", metavar="CALIB",
                   help="nulls fitted on a clean recording of the same rig: a `lidar-fg calibrate` or `detect` output "
                        "folder, or its calibration.json; default: fitted on this dataset (self-calibration)")
    s.add_argument("--report", action="store_true", help="also write OUT/report.html")
    s.add_argument("--mcap", action="store_true", help="also write OUT/results.mcap for Foxglove (docs/live.md)")
    s.add_argument("--target", action="append", metavar="NAME",
                   help="judge only this target (repeatable; default: every target, each into OUT/<target>/ when "
                        "there are several)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    _bag_topic_arguments(s, on_the_fly=True)
    s.set_defaults(func=cmd_detect)

    s = sub.add_parser("live", help="live ROS 2 over Zenoh: PointCloud2 in; pose, offset and verdict out per frame")
    s.add_argument("dataset", help="dataset folder with the reference recording and the target's scanner.json")
    s.add_argument("--out", required=True, help="sync.csv, integrity.csv, results.mcap at the end (or on Ctrl-C)")
    s.add_argument("--calibration", metavar="CALIB", help="nulls for the verdicts (`lidar-fg calibrate`); "
                   "without, every verdict is unverifiable")
    s.add_argument("--target", help="the target scanner's name (default: the first target)")
    s.add_argument("--config", help="DetectConfig JSON (default: built-in defaults, online)")
    s.add_argument("--prefix", default="lidar_fg", help="results on PREFIX/TARGET/pose and PREFIX/TARGET/result")
    s.add_argument("--frames", type=int, help="stop after this many frames")
    s.add_argument("--idle-timeout", type=float, help="stop after this many seconds without a frame")
    s.add_argument("--quiet", action="store_true", help="no progress bars, no line per frame")
    _zenoh_args(s)
    s.set_defaults(func=cmd_live)

    s = sub.add_parser("publish", help="publish a recorded scanner's frames as PointCloud2 over Zenoh (for `live`)")
    s.add_argument("dataset")
    s.add_argument("--scanner", help="default: the target")
    s.add_argument("--rate", type=float, default=10.0, help="frames per second (0: as fast as possible)")
    s.add_argument("--frames", type=int, help="publish only the first N frames")
    s.add_argument("--wait", type=float, default=30.0, help="seconds to wait for a subscriber (default 30)")
    _zenoh_args(s)
    s.set_defaults(func=cmd_publish)

    s = sub.add_parser("calibrate", help="fit the integrity nulls on a clean recording: CALIB/calibration.json")
    s.add_argument("dataset", help="a clean recording (no attacks) of the rig and layout to be judged later")
    s.add_argument("--out", required=True)
    s.add_argument("--mode", choices=["offline", "online"], help="sync mode (default offline)")
    s.add_argument("--config", help="DetectConfig JSON (as saved in OUT/detect_config.json)")
    s.add_argument("--quiet", action="store_true", help="no progress bars")
    s.set_defaults(func=cmd_calibrate)

    s = sub.add_parser("report", help="OUT/report.html (figures, calibration, ROC) from a detect output folder")
    s.add_argument("out")
    s.add_argument("--dataset", help="dataset folder (default: the one recorded in OUT/summary.json)")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("eval", help="compare sync / detect outputs with the dataset's truth/")
    s.add_argument("dataset")
    s.add_argument("out")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("bench", help="run benchmarks; writes bench.json and bench.md")
    s.add_argument("names", nargs="*", help="benchmark names or globs (default: all)")
    s.add_argument("--out", default="bench_out")
    s.add_argument("--quick", action="store_true", help="few repetitions, small sizes (smoke run)")
    s.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    s.add_argument("--seeds", help="many-seed benchmarks (generality.*): N < 1001 (the first N evaluation "
                                   "seeds), one seed, 'A,B,...' or 'A-B'")
    s.add_argument("--frames", type=int, help="many-seed benchmarks: target frames per seed")
    s.add_argument("--modes", help="many-seed benchmarks: comma-separated subset of their modes (generality: "
                                   "offline,online,paper; default all)")
    s.set_defaults(func=cmd_bench)

    s = sub.add_parser("demo", help="run the main job on an embedded default scenario")
    s.add_argument("--out", default="demo_out")
    s.add_argument("--frames", type=int, default=60)
    s.add_argument(
        "--seed",
        type=int,
        default=1,
        help="scenario seed (default 1; seed 0 is a known failure case, see docs/similarity.md)",
    )
    s.set_defaults(func=cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    from tqdm.contrib.logging import logging_redirect_tqdm  # log lines above the progress bars, not inside them

    try:
        with logging_redirect_tqdm():
            return args.func(args)
    except LidarFgError as e:
        print(f"lidar-fg {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
