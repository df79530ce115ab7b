"""``sbds-bench``: run campaigns on the HIL, re-make reports, list the procedures, replay, export.

- ``sbds-bench run CAMPAIGN.toml [--out DIR]``: validate the campaign (nothing is written
  when it is wrong), bring up the HIL, run every test with progress, write report.md,
  report.html and results.json, and print where the report is. Ctrl-C stops; running the
  same command again with the same ``--out`` resumes (finished tests are kept and skipped).
- ``sbds-bench report RUN_DIR``: analyse the recordings again and rewrite the report.
- ``sbds-bench list``: the test procedures (a campaign's ``protocol`` values) and their parameters.
- ``sbds-bench replay FILE``: a time history (CSV t_s,zr_m or .npy) with and without SBDS.
- ``sbds-bench export RUN_DIR --csv --mf4``: every test's recording as CSV and/or ASAM
  MDF4 (DAQ channels with units and the test's parameters; the CAN log as bus logging).
"""

from __future__ import annotations

import argparse
import datetime
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from bench.campaign import Campaign, describe_procedures, load_campaign, parse_campaign
from bench.executor import add_executor_arguments, cluster_from_args
from bench.launch import BusChoice
from bench.mdf4 import can_log_to_mf4, recording_to_mf4
from bench.recorder import to_csv
from bench.report import write_report
from bench.results import analyse_all
from bench.runner import CampaignRunner, hil_faults, load_run_tests
from firmware_sim.physics.parameters import SuspensionParameters, load_parameters
from protocols.errors import ConfigError
from runtime.bus import resolve_bus_config
from runtime.cli import ArgumentParser, add_debug_argument, run_main
from runtime.config import load_toml


def _say(msg: str) -> None:
    print(f"[sbds-bench] {msg}", flush=True)


def _run_dir(campaign: Campaign, out: str | None) -> Path:
    run = Path(out) if out else campaign.run_dir(datetime.datetime.now())
    if run.exists() and not run.is_dir():
        raise ConfigError("--out must be a directory", file=str(run))
    stored = run / "campaign.toml"
    if stored.exists() and stored.read_text(encoding="utf-8") != campaign.text:
        raise ConfigError("holds a run of another campaign (or an edited one); give a new --out",
                          file=str(run))
    return run


def make_report(campaign: Campaign, run_dir: Path, params: SuspensionParameters,
                wall_s: float | None = None, failed: dict[str, str] | None = None) -> Path:
    """Analyse the finished tests of ``run_dir`` and write its report; returns report.html."""
    _say("analysing")
    tests = load_run_tests(campaign, run_dir, params)
    analyses = analyse_all(tests, params)
    walls = {}
    for marker in sorted((run_dir / "tests").glob("*.done.json")):
        info = json.loads(marker.read_text())
        walls[info["test"]] = round(info.get("wall_s", 0.0), 2)
    timing = {"clock": campaign.tests[0].clock if campaign.tests else "", "test_wall_s": walls}
    if wall_s is not None:
        timing["campaign_wall_s"] = round(wall_s, 1)
    faults = hil_faults(run_dir) + [f"{name}: FAILED: {why}" for name, why in (failed or {}).items()]
    faults += [f"{t.name}: {f}" for t in tests for f in t.faults]
    md, html, js = write_report(run_dir, tests, analyses, campaign=campaign, timing=timing, faults=faults,
                                params=params)
    return html


def _check_bus(args: argparse.Namespace) -> None:
    """An unknown --interface is refused before a run directory is made (not by the HIL
    after it: a failed run would leave an empty one behind).

    Raises
    ------
    BusUnavailableError
        Unknown interface name (the line lists the allowed ones).
    """
    if args.interface != "auto":
        resolve_bus_config(interface=args.interface, channel=args.channel)


def _check_only(campaign: Campaign, only: Sequence[str] | None) -> None:
    """An ``--only`` name the campaign does not have is refused before a run directory is
    made: it used to run nothing and write an empty report (a comma list was one name)."""
    names = [t.name for t in campaign.tests]
    unknown = [n for n in (only or ()) if n not in names]
    if unknown:
        hint = " (repeat --only for each test, no comma list)" if any("," in n for n in unknown) else ""
        raise ConfigError(f"no test {unknown[0]!r} in campaign {campaign.name}{hint}; "
                          f"allowed: {', '.join(names)}", key="--only")


def cmd_run(args: argparse.Namespace) -> int:
    params = load_parameters(args.params)
    campaign = load_campaign(args.campaign, params=params)
    _check_bus(args)
    _check_only(campaign, args.only)
    run_dir = _run_dir(campaign, args.out)
    if args.monitor and (getattr(args, "workers", None) is not None or getattr(args, "scheduler", None)):
        raise ConfigError("--monitor watches the one HIL of a serial run; allowed: --monitor without "
                          "--workers/--scheduler (each Dask worker runs its own HIL on its own bus)")
    # Connect (or start the local cluster) before anything is written: a scheduler that
    # does not answer leaves no run directory behind.
    cluster = cluster_from_args(args)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        _say(f"campaign {campaign.name}: {len(campaign.tests)} tests -> {run_dir}")
        runner = CampaignRunner(campaign, run_dir, params, bus=BusChoice(args.interface, args.channel),
                                live_monitor=args.monitor)
        start = time.monotonic()
        if cluster is None:
            summary = runner.run(resume=not args.no_resume, only=args.only or None)
        else:
            _say(f"dask: {cluster.workers()} worker(s) at {cluster.client.scheduler.address}"
                 + (f", dashboard {cluster.dashboard}" if cluster.dashboard else ""))
            summary = runner.run_distributed(cluster, resume=not args.no_resume, only=args.only or None)
    finally:
        if cluster is not None:
            cluster.close()
    html = make_report(campaign, run_dir, params, time.monotonic() - start, summary.failed)
    _say(f"ran {len(summary.ran)}, skipped {len(summary.skipped)} (done before), failed {len(summary.failed)} "
         f"in {time.monotonic() - start:.0f} s")
    print(f"report: {run_dir / 'report.md'} and {html}")
    return 1 if summary.failed else 0


def _stored_campaign(run_dir: Path) -> tuple[Campaign, SuspensionParameters]:
    stored = run_dir / "campaign.toml"
    if not stored.is_file():
        raise ConfigError("not a run directory (no campaign.toml)", file=str(run_dir))
    base = run_dir
    info_path = run_dir / "run.json"
    if info_path.is_file():
        first = json.loads(info_path.read_text().splitlines()[0])
        if first.get("file"):
            base = Path(first["file"]).resolve().parent
    data, text = load_toml(stored)
    campaign = parse_campaign(data, file=str(stored), text=text, base_dir=base)
    params = load_parameters(run_dir / "parameters.toml") if (run_dir / "parameters.toml").exists() \
        else load_parameters()
    return campaign, params


def cmd_report(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    campaign, params = _stored_campaign(run_dir)
    html = make_report(campaign, run_dir, params)
    print(f"report: {run_dir / 'report.md'} and {html}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    print(describe_procedures())
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    path = Path(args.file)
    if not path.is_file():
        raise ConfigError("file not found (expected CSV t_s,zr_m or .npy)", file=str(path))
    _check_bus(args)
    text = (f'[campaign]\nname = "replay_{path.stem}"\ndescription = "replay of {path.name}"\n\n'
            f'[[test]]\nprotocol = "replay"\npath = "{path.resolve()}"\n')
    tmp = Path(args.out or f"runs/replay_{path.stem}")
    tmp.mkdir(parents=True, exist_ok=True)
    camp_file = tmp / "replay_campaign.toml"
    if not camp_file.exists():
        camp_file.write_text(text, encoding="utf-8")
    args.campaign, args.out = str(camp_file), str(tmp)
    return cmd_run(args)


def cmd_export(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    if not args.csv and not args.mf4:
        raise ConfigError("nothing to export; allowed: --csv, --mf4 or both")
    if not run_dir.is_dir():
        raise ConfigError("no such run directory", file=str(run_dir))
    recs = sorted((run_dir / "tests").glob("*.rec"))
    if not recs:
        raise ConfigError("no recordings (tests/*.rec)", file=str(run_dir))
    if args.test:
        names = sorted({r.stem.split(".seg")[0] for r in recs})
        recs = [r for r in recs if r.stem == args.test or r.stem.startswith(f"{args.test}.seg")]
        if not recs:
            raise ConfigError(f"no recording of test {args.test!r}; allowed: {', '.join(names)}",
                              file=str(run_dir))
    start = time.monotonic()
    for n, rec in enumerate(recs, 1):
        written = []
        if args.csv:
            out = Path(args.out) if args.out else run_dir / "csv"
            out.mkdir(parents=True, exist_ok=True)
            rows = to_csv(rec, out / f"{rec.stem}.csv")
            written.append(f"{out / (rec.stem + '.csv')}: {rows} rows")
        if args.mf4:
            out = Path(args.out) if args.out else run_dir / "mf4"
            out.mkdir(parents=True, exist_ok=True)
            daq = recording_to_mf4(rec, out / f"{rec.stem}.mf4")
            written.append(f"{daq.path}: {daq.rows} samples x {daq.channels} channels, "
                           f"{daq.size_bytes / 1e6:.1f} MB in {daq.seconds:.2f} s")
            blf = rec.with_suffix(".blf")
            if blf.is_file():
                bus = can_log_to_mf4(blf, out / f"{rec.stem}.can.mf4")
                written.append(f"{bus.path}: {bus.rows} CAN frames, {bus.size_bytes / 1e6:.1f} MB in {bus.seconds:.2f} s")
            else:
                written.append(f"{blf.name}: no CAN log beside the recording")
        elapsed = time.monotonic() - start
        eta = f"; ETA {elapsed / n * (len(recs) - n):.0f} s" if n < len(recs) else ""
        for line in written:
            print(f"[{n}/{len(recs)}{eta}] {line}", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``sbds-bench`` argument parser."""
    p = ArgumentParser(prog="sbds-bench", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)

    def bus(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--interface", default="auto",
                        help="auto: socketcan vcan0 where it exists, else a loopback bridge on 127.0.0.1 "
                             "(default); remote; or any python-can interface")
        sp.add_argument("--channel", help="bus channel (socketcan: vcan0)")
        sp.add_argument("--params", metavar="TOML", help="suspension parameters (default: shipped)")
        sp.add_argument("--no-resume", action="store_true", help="run finished tests again")
        sp.add_argument("--only", action="append", metavar="TEST", help="run only this test (repeatable)")
        sp.add_argument("--monitor", action="store_true",
                        help="also start sbds-monitor on the HIL's bus and print the address of its page (127.0.0.1)")
        add_debug_argument(sp)

    sp = sub.add_parser("run", help="run a campaign on the HIL")
    sp.add_argument("campaign", metavar="CAMPAIGN.toml")
    sp.add_argument("--out", metavar="DIR", help="run directory (default: the campaign's out template)")
    add_executor_arguments(sp, "tests (each worker runs a HIL of its own)")
    bus(sp)
    sp.set_defaults(func=cmd_run)
    sp = sub.add_parser("report", help="analyse a run directory again and rewrite its report")
    sp.add_argument("run_dir", metavar="RUN_DIR")
    add_debug_argument(sp)
    sp.set_defaults(func=cmd_report)
    sp = sub.add_parser("list", help="the test procedures (protocol values) and their parameters")
    add_debug_argument(sp)
    sp.set_defaults(func=cmd_list)
    sp = sub.add_parser("replay", help="replay a displacement time history with and without SBDS")
    sp.add_argument("file", metavar="FILE")
    sp.add_argument("--out", metavar="DIR")
    bus(sp)
    sp.set_defaults(func=cmd_replay)
    sp = sub.add_parser("export", help="write the recordings of a run as CSV and/or ASAM MDF4")
    sp.add_argument("run_dir", metavar="RUN_DIR")
    sp.add_argument("--csv", action="store_true", help="CSV: t_s, valid and one column per DAQ channel")
    sp.add_argument("--mf4", action="store_true",
                    help="ASAM MDF4: the DAQ channels with units, comments and the test's parameters (NAME.mf4), "
                         "and the CAN log as MDF4 bus logging (NAME.can.mf4)")
    sp.add_argument("--test", help="only this test")
    sp.add_argument("--out", metavar="DIR", help="where the files go (default RUN_DIR/csv and RUN_DIR/mf4)")
    add_debug_argument(sp)
    sp.set_defaults(func=cmd_export)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``sbds-bench``."""
    return run_main(lambda a: a.func(a), build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
