"""What an archive's size would be at a lower precision: every float of every message of an
MCAP file written by `fdir simulate --out` rounded to N significant digits, the messages
re-encoded as JSON (orjson) and compressed with zstd as the archive's chunks are (level 1,
the writer's; and 3 and 19), against the same at full precision.

    python bench/archive_precision.py FILE [--digits 4 5 6 7 9] [--levels 1 3 19] [--chunk-mb 3]

Prints, for each precision, the JSON megabytes and the zstd megabytes at each level (the
messages compressed in chunks of about --chunk-mb, as the writer cuts them). The archive
itself keeps every float to the bit: this measures what a lossy archive would gain, for the
decision it needs.
"""

from __future__ import annotations

import argparse

import orjson
import zstandard

from fdir.service.mcap_io import read_messages


def rounded(value, digits: int):
    if isinstance(value, float):
        return float(f"{value:.{digits}g}")
    if isinstance(value, list):
        return [rounded(v, digits) for v in value]
    if isinstance(value, dict):
        return {k: rounded(v, digits) for k, v in value.items()}
    return value


def compressed_mb(payloads: list[bytes], level: int, chunk_bytes: int) -> float:
    compressor = zstandard.ZstdCompressor(level=level)
    total, chunk, size = 0, [], 0
    for payload in payloads:
        chunk.append(payload)
        size += len(payload)
        if size >= chunk_bytes:
            total += len(compressor.compress(b"".join(chunk)))
            chunk, size = [], 0
    if chunk:
        total += len(compressor.compress(b"".join(chunk)))
    return total / 1e6


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("file")
    parser.add_argument("--digits", type=int, nargs="+", default=[4, 5, 6, 7, 9])
    parser.add_argument("--levels", type=int, nargs="+", default=[1, 3, 19])
    parser.add_argument("--chunk-mb", type=float, default=3.0)
    args = parser.parse_args(argv)
    payloads = [payload for _, _, payload, _ in read_messages(args.file, log_time_order=False)]
    chunk_bytes = int(args.chunk_mb * 1e6)
    print(f"{args.file}: {len(payloads)} messages")
    print("| precision | JSON MB | " + " | ".join(f"zstd {lv} MB" for lv in args.levels) + " |")
    print("|---|---|" + "---|" * len(args.levels))
    rows = [("full (as archived)", payloads)]
    for digits in args.digits:
        rows.append((f"{digits} significant digits",
                     [orjson.dumps(rounded(orjson.loads(p), digits)) for p in payloads]))
    for label, encoded in rows:
        sizes = [compressed_mb(encoded, level, chunk_bytes) for level in args.levels]
        print(f"| {label} | {sum(map(len, encoded)) / 1e6:.1f} | "
              + " | ".join(f"{s:.1f}" for s in sizes) + " |", flush=True)


if __name__ == "__main__":
    main()
