"""The checks deploy/e2e.sh makes on what the containers wrote (run on the host, with the project
installed there). One line per check; the first failure ends with exit status 1.

    python deploy/check_run.py run RUN_DIR HOST_RUN_DIR     # a complete run against `cosim run`'s
    python deploy/check_run.py drill RUN_DIR NODE           # an aborted run that lost NODE
    python deploy/check_run.py mcap FILE                    # FILE decodes, message by message
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from cosim import codec
from cosim.tools.recording import message_kind


class CheckError(Exception):
    pass


def decode_mcap(path: Path) -> dict[str, int]:
    """Every message of a finished MCAP file read with the mcap library and decoded as its channel's
    message type; the count per type. Finished: summary and index written, counts as they say."""
    counts: dict[str, int] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            raise CheckError(f"{path}: no summary section: the recording was not finished")
        run = None
        for _schema, channel, message in reader.iter_messages():
            kind = message_kind(channel.topic)
            if kind is None:
                raise CheckError(f"{path}: channel {channel.topic!r} is not a cosim key expression")
            run = run or channel.topic.split("/")[1]
            try:
                codec.decode(kind, message.data, run)
            except codec.DecodeError as exc:
                raise CheckError(f"{path}: {channel.topic} at {message.log_time} ns: {exc}") from None
            counts[kind] = counts.get(kind, 0) + 1
    if sum(counts.values()) != summary.statistics.message_count:
        raise CheckError(f"{path}: {sum(counts.values())} messages read, the summary says "
                         f"{summary.statistics.message_count}")
    if not counts.get("results"):
        raise CheckError(f"{path}: no results messages")
    return counts


def summary(run_dir: Path) -> dict[str, object]:
    path = run_dir / "summary.json"
    if not path.is_file():
        raise CheckError(f"{path}: missing")
    data: dict[str, object] = json.loads(path.read_text())
    return data


def check_run(run_dir: Path, host_dir: Path) -> None:
    s = summary(run_dir)
    if s.get("status") != "ok":
        raise CheckError(f"{run_dir}/summary.json: status {s.get('status')!r} ({s.get('reason')}), expected 'ok'")
    print(f"summary: status ok, {s.get('rows', '?')} rows, stepping {s.get('wall_time_s')} s")
    counts = decode_mcap(run_dir / "run.mcap")
    print(f"run.mcap: {sum(counts.values())} messages decoded ({', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})")
    ours, host = np.load(run_dir / "timeseries.npy"), np.load(host_dir / "timeseries.npy")
    if ours.dtype != host.dtype or ours.shape != host.shape:
        raise CheckError(f"timeseries.npy: {ours.shape} {ours.dtype} against the host's {host.shape} {host.dtype}")
    if ours.tobytes() != host.tobytes():
        fields = [n for n in ours.dtype.names or () if ours[n].tobytes() != host[n].tobytes()]
        raise CheckError(f"timeseries.npy: differs from the host's `cosim run` in {', '.join(fields)}")
    print(f"timeseries.npy: {len(ours)} rows x {len(ours.dtype.names or ())} fields, bit-identical to the host's run")


def check_drill(run_dir: Path, node: str) -> None:
    s = summary(run_dir)
    reason = str(s.get("reason", ""))
    if s.get("status") != "aborted" or node not in reason:
        raise CheckError(f"{run_dir}/summary.json: status {s.get('status')!r}, reason {reason!r}: "
                         f"expected aborted, naming {node}")
    print(f"summary: status aborted, {reason}")
    ts = np.load(run_dir / "timeseries.npy")
    if len(ts) < 2 or not np.all(np.diff(ts["t_s"]) > 0):
        raise CheckError(f"{run_dir}/timeseries.npy: {len(ts)} rows, expected the steps before the loss")
    print(f"timeseries.npy: the {len(ts)} rows before the loss")


def main(argv: list[str]) -> int:
    try:
        if len(argv) == 3 and argv[0] == "run":
            check_run(Path(argv[1]), Path(argv[2]))
        elif len(argv) == 3 and argv[0] == "drill":
            check_drill(Path(argv[1]), argv[2])
        elif len(argv) == 2 and argv[0] == "mcap":
            counts = decode_mcap(Path(argv[1]))
            print(f"{argv[1]}: {sum(counts.values())} messages decoded")
        else:
            print(__doc__, file=sys.stderr)
            return 2
    except (CheckError, OSError, ValueError) as exc:
        print(f"check failed: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
