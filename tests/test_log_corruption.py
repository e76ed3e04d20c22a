"""Damaged logs: one line per problem (exit 2), and what is still readable is read.

Real logs, damaged for real: bytes flipped in a compressed chunk and in a chunk's CRC, messages
that are not JSON or not their schema, files cut short."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
from mcap.reader import make_reader
from mcap.records import ChunkIndex
from rich.console import Console
from typer.testing import CliRunner

from ctm.common.messages import MESSAGES
from ctm.common.scenario import load_scenario
from ctm.apps.campaign import load_campaign, reuse
from ctm.apps.pool import mcap_path, record_inproc
from ctm.cli import app
from ctm.runtime.log import LogWriter, read_log, topic

TICKS = 1000  # duration=1 at 1 kHz
CRC_AT = 1 + 8 + 3 * 8  # in a Chunk record: opcode, length, start and end time, uncompressed size, then the CRC


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return record_inproc(load_scenario("paper-2link", ["duration=1"]), tmp_path_factory.mktemp("logs") / "run.mcap",
                         "run")


def chunks(path: Path) -> list[ChunkIndex]:
    with open(path, "rb") as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda i: i.chunk_start_offset)


def ticks_in(index: ChunkIndex, log: Path) -> range:
    """The ticks a chunk of `log` (or of a copy) holds: a message's log time is tick 0's time (that of
    the start Event, the log's first message) plus its tick's time, 1 ms a tick."""
    origin = chunks(log)[0].message_start_time
    last = min(round((index.message_end_time - origin) / 1e6), TICKS - 1)  # the end Event comes at t = 1 s
    return range(round((index.message_start_time - origin) / 1e6), last + 1)


def flipped(log: Path, out: Path, at: int, count: int = 1) -> Path:
    data = bytearray(log.read_bytes())
    for i in range(at, at + count):
        data[i] ^= 0xFF
    out.write_bytes(data)
    return out


def cut(log: Path, out: Path, size: int) -> Path:
    out.write_bytes(log.read_bytes()[:size])
    return out


def crc_flipped(log: Path, out: Path, number: int) -> tuple[Path, str]:
    """The log with chunk `number`'s stored CRC damaged (its data intact), and the CRC part of the line."""
    index = chunks(log)[number - 1]
    at = index.chunk_start_offset + CRC_AT
    crc = int.from_bytes(log.read_bytes()[at:at + 4], "little")
    return flipped(log, out, at), f"fails its CRC check (stored {crc ^ 0xFF:#010x}, computed {crc:#010x})"


def ticks(path: Path) -> set[int]:
    return set(read_log(path).trace.seq.tolist())


def test_a_chunk_that_does_not_decompress_is_skipped_and_the_others_read(log: Path, tmp_path: Path) -> None:
    second = chunks(log)[1]
    data_at = second.chunk_start_offset + second.chunk_length - second.compressed_size  # the data ends the record
    bad = flipped(log, tmp_path / "zstd.mcap", data_at, 4)  # zstd's frame magic
    lost = ticks_in(second, log)
    damaged = read_log(bad)
    assert damaged.problems == [f"{bad}: chunk 2 does not decompress (error determining content size from frame "
                                f"header): ticks {lost[0]} to {lost[-1]} lost"]
    assert damaged.complete and not damaged.warning
    assert ticks(bad) == set(range(TICKS)) - set(lost)


def test_bytes_flipped_inside_compressed_data_never_go_unnoticed(log: Path, tmp_path: Path) -> None:
    # zstd decompresses many such flips without a word (the writer stores no zstd checksum): the
    # chunk's CRC is what catches them, and the whole chunk is dropped rather than read wrong.
    second = chunks(log)[1]
    lost = set(ticks_in(second, log))
    for offset in range(1000, second.compressed_size, 20000):
        bad = flipped(log, tmp_path / "flip.mcap", second.chunk_start_offset + second.chunk_length - offset)
        problem, = read_log(bad).problems
        assert problem.startswith(f"{bad}: chunk 2 ") and problem.endswith(f": ticks {min(lost)} to {max(lost)} lost")
        assert "fails its CRC check" in problem or "does not decompress" in problem
        assert ticks(bad) == set(range(TICKS)) - lost


def test_a_chunk_whose_crc_fails_is_skipped(log: Path, tmp_path: Path) -> None:
    bad, crc = crc_flipped(log, tmp_path / "crc.mcap", 3)
    lost = ticks_in(chunks(log)[2], log)
    assert read_log(bad).problems == [f"{bad}: chunk 3 {crc}: ticks {lost[0]} to {lost[-1]} lost"]
    assert ticks(bad) == set(range(TICKS)) - set(lost)


def test_the_last_chunk_lost_is_all_ticks_from_its_first_on(log: Path, tmp_path: Path) -> None:
    last_ticks = [i for i in chunks(log) if ticks_in(i, log)[-1] == TICKS - 1][0]
    number = chunks(log).index(last_ticks) + 1
    bad, crc = crc_flipped(log, tmp_path / "last.mcap", number)
    first = ticks_in(last_ticks, log)[0]
    assert read_log(bad).problems == [f"{bad}: chunk {number} {crc}: ticks from {first} on lost"]
    assert ticks(bad) == set(range(first))


def rewritten(log: Path, out: Path, replace: dict[tuple[str, int], bytes], scenario=None) -> Path:
    """The log written again by LogWriter, message for message (ctm's own: the reader leaves the views
    alone), some messages' bytes replaced: by (topic, index on its channel); with `scenario`, that
    one in its metadata instead of the run's."""
    kinds = {topic(kind): kind for kind in MESSAGES}
    original = read_log(log)
    writer = LogWriter(out, scenario or original.trace.scenario, original.run_id)
    with open(log, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=list(kinds), log_time_order=False):
            data = replace.get((channel.topic, message.sequence), message.data)
            writer.write(kinds[channel.topic], msgspec.Raw(data), message.log_time)  # Raw: written as it is
    writer.close()
    return out


def test_undecodable_messages_are_named_by_channel_and_tick_and_the_rest_is_read(log: Path, tmp_path: Path) -> None:
    bad = rewritten(log, tmp_path / "messages.mcap", {
        ("/telemetry", 500): b'{"seq":500,"t":0.5}',  # JSON, but not a Telemetry: its tick is still there
        ("/state", 600): b"\xff{not json",  # not JSON: named by its index and log time
    })
    damaged = read_log(bad)
    assert damaged.problems == [
        f"{bad}: /telemetry message of tick 500 does not decode (Object missing required field `q_d`); skipped",
        f"{bad}: /state message at index 600 (log time {chunks(log)[0].message_start_time + 600_000_000} ns) does not decode "
        "(JSON is malformed: invalid character (byte 0)); skipped",
    ]
    assert damaged.complete and ticks(bad) == set(range(TICKS)) - {500, 600}  # the 399 ticks after them too
    assert damaged.counts["state"] == damaged.counts["telemetry"] == TICKS - 1


def test_a_truncated_log_is_read_up_to_its_last_complete_chunk_and_is_not_damaged(log: Path, tmp_path: Path) -> None:
    third = chunks(log)[2]
    short = cut(log, tmp_path / "cut.mcap", third.chunk_start_offset + third.chunk_length // 2)
    truncated = read_log(short)
    last = ticks_in(chunks(log)[1], log)[-1]
    assert not truncated.complete and truncated.problems == []
    assert truncated.warning == (f"{short}: log is truncated (the recorder did not finish it); read {last + 1} ticks "
                                 f"up to t = {last / 1000:.3f} s of 1 s")
    assert ticks(short) == set(range(last + 1))


def test_a_truncated_log_still_has_its_chunks_checked_one_by_one(log: Path, tmp_path: Path) -> None:
    bad, crc = crc_flipped(log, tmp_path / "crc.mcap", 2)
    short = cut(bad, tmp_path / "cut.mcap", chunks(log)[3].chunk_start_offset)  # chunks 1 to 3 whole
    damaged = read_log(short)
    lost = ticks_in(chunks(log)[1], log)
    assert damaged.problems == [f"{short}: chunk 2 {crc}: ticks {lost[0]} to {lost[-1]} lost"]
    assert not damaged.complete and "log is truncated" in damaged.warning
    assert ticks(short) == set(range(ticks_in(chunks(log)[2], log)[-1] + 1)) - set(lost)


def test_a_damaged_summary_is_one_line_and_every_chunk_is_still_read(log: Path, tmp_path: Path) -> None:
    footer = log.stat().st_size - 8 - (1 + 8 + 8 + 8 + 4)  # magic last; before it the Footer record
    bad = flipped(log, tmp_path / "footer.mcap", footer)  # its opcode
    damaged = read_log(bad)
    assert damaged.problems == [f"{bad}: its summary is unreadable (unpack requires a buffer of 8 bytes), "
                                "so it was read from the start"]
    assert damaged.complete and ticks(bad) == set(range(TICKS))


@pytest.mark.processes
def test_the_cli_prints_one_line_per_problem_exits_2_and_evaluates_what_it_read(log: Path, tmp_path: Path) -> None:
    crc, _ = crc_flipped(log, tmp_path / "crc.mcap", 2)
    messages = rewritten(log, tmp_path / "messages.mcap", {("/truth", 10): b"[]"})
    short = cut(log, tmp_path / "cut.mcap", chunks(log)[2].chunk_start_offset)
    first, first_crc = crc_flipped(log, tmp_path / "first.mcap", 1)
    nothing = cut(first, tmp_path / "nothing.mcap", chunks(log)[1].chunk_start_offset)  # only chunk 1, damaged
    damage, = read_log(crc).problems
    command = [sys.executable, "-m", "ctm.cli", "evaluate", "--json", *map(str, (crc, messages, short, nothing))]
    ran = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert ran.returncode == 2 and "Traceback" not in ran.stderr
    assert ran.stderr.splitlines() == [
        f"error: {damage}",
        f"error: {messages}: /truth message at index 10 (log time {chunks(log)[0].message_start_time + 10_000_000} ns) "
        "does not decode (Expected `object`, got `array`); skipped",
        f"warning: {read_log(short).warning}",
        f"error: {nothing}: chunk 1 {first_crc}: ticks from 0 on lost",
        f"error: {nothing}: the run holds no tick with both a State and a Telemetry message",
    ]
    results = [json.loads(line) for line in ran.stdout.splitlines()]
    assert [r["steps"] for r in results] == [TICKS - len(ticks_in(chunks(log)[1], log)), TICKS - 1,
                                             ticks_in(chunks(log)[1], log)[-1] + 1]
    assert results[0]["problems"] == [damage] and "problems" not in results[2]
    truncated = CliRunner().invoke(app, ["evaluate", str(short), str(log)])
    # Not damaged, so not exit 2; cut short, so its outcome is aborted: exit 3.
    assert truncated.exit_code == 3 and truncated.stderr.startswith("warning:") and truncated.stderr.count("\n") == 1


def test_report_exits_2_with_one_line_per_problem_and_reports_what_it_read(log: Path, tmp_path: Path) -> None:
    bad, crc = crc_flipped(log, tmp_path / "crc.mcap", 2)
    result = CliRunner().invoke(app, ["report", str(bad), "--out", str(tmp_path / "report")])
    lost = ticks_in(chunks(log)[1], log)
    assert result.exit_code == 2
    assert result.stderr.splitlines() == [f"error: {bad}: chunk 2 {crc}: ticks {lost[0]} to {lost[-1]} lost"]
    report = (tmp_path / "report" / "report.md").read_text()
    assert "## Problems" in report and f"chunk 2 {crc}" in report and "![torque](torque.png)" in report


def test_a_resumed_campaign_sets_a_damaged_log_aside_to_run_it_again(log: Path, tmp_path: Path) -> None:
    spec = tmp_path / "tiny.toml"
    spec.write_text('base = "paper-2link"\n[set]\nduration = 1.0\n')
    run, = load_campaign(str(spec)).runs
    path = mcap_path(tmp_path, run.run_id)
    _, crc = crc_flipped(log, path, 1)
    console = Console(file=io.StringIO())
    assert reuse(run, tmp_path, console) is None  # so it is run again
    lost = ticks_in(chunks(log)[0], log)
    assert console.file.getvalue().splitlines() == [
        f"warning: {path}: chunk 1 {crc}: ticks {lost[0]} to {lost[-1]} lost; kept as {path.name}.damaged, "
        f"running {run.run_id} again"]
    assert not path.exists() and read_log(path.with_name(path.name + ".damaged")).problems
    cut(log, path, chunks(log)[1].chunk_start_offset)
    assert reuse(run, tmp_path, console) is None and path.exists()  # interrupted: run again, as before, silently
    path.write_bytes(log.read_bytes())
    assert reuse(run, tmp_path, console).status == "reused" and len(console.file.getvalue().splitlines()) == 1


@pytest.mark.parametrize("edit, said", [
    (("paper-panda6", ["duration=1"]), "the scenario says robot panda6 with 6 joints, the messages have 2"),
    (("paper-2link", ["duration=3"]), "the plant's end Event counts 1000 ticks, the scenario has 3000"),
    (("paper-2link", ["duration=1", "clock.rate=500"]), "the scenario's period is 0.002 s, but tick 999 of the "
                                                         "messages is at t = 0.999 s"),
], ids=["robot", "duration", "rate"])
def test_metadata_edited_to_another_scenario_is_one_line_and_exit_2(log: Path, tmp_path: Path, edit, said) -> None:
    edited = rewritten(log, tmp_path / "edited.mcap", {}, load_scenario(*edit))
    ran = CliRunner().invoke(app, ["evaluate", str(edited)])
    assert ran.exit_code == 2 and ran.stderr == f"error: {edited}: {said}: the metadata was edited, or is another run's\n"
