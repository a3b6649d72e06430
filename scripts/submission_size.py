#!/usr/bin/env python3
"""What a stop would submit: the commits BASE..HEAD, packed as git sends them, and their diffs added up.

The workplace refuses a whole submission over 512 MiB packed or over 256 MiB of diffs (all its commits' diffs
added up as text; a file added in one commit and removed in a later one counts twice). Sessions 21 and 22 lost
every commit that way: their lanes committed the checkpoints of evidence/inflight/ (~16 MB a run) every 45
minutes. This script tells how much of both limits the session has used, and ``--with PATH`` what committing the
working tree's changes under PATH would add, so that a keeper can commit checkpoints only while they fit
(scripts/keep_loop.sh).

Diffs are counted the way that cannot under-count a binary file: a text change by the length of its patch, a
binary change by its old plus its new blob (a checkpoint replaced counts both).

BASE is the commit the session started from (the landed main): ``--base``, else the file logs/landed-base,
which the start of a session writes with ``git rev-parse HEAD > logs/landed-base`` (docs/runs.md).

Usage: python scripts/submission_size.py [--base REV] [--with PATH ...] [--max-diff-mib N] [--max-pack-mib N]
Exit 0 when within both maxima (default: the workplace's limits), 1 when over, 2 on bad input.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

PACK_LIMIT_MIB, DIFF_LIMIT_MIB = 512, 256
MIB = 1 << 20


def git(*args: str, stdin: bytes | None = None) -> bytes:
    return subprocess.run(["git", *args], input=stdin, capture_output=True, check=True).stdout


def blob_sizes(shas: list[str]) -> dict[str, int]:
    shas = sorted({s for s in shas if s.strip("0")})
    if not shas:
        return {}
    out = git("cat-file", "--batch-check=%(objectname) %(objectsize)", stdin="\n".join(shas).encode() + b"\n")
    return {sha: int(n) for sha, n in (line.split() for line in out.decode().splitlines())}


def committed_diff_bytes(base: str) -> int:
    """Patch text of every text change in base..HEAD, plus old + new size of every binary change."""
    text = len(git("log", "-p", "--no-color", "--format=", f"{base}..HEAD"))
    # one listing gives each commit's raw lines (old and new blob of a path) and numstat lines ("-\t-\tpath": binary)
    out = git("log", "--raw", "--numstat", "--no-abbrev", "--no-renames", "--format=@%H", f"{base}..HEAD").decode()
    blobs: dict[str, tuple[str, str]] = {}
    shas: list[str] = []
    for line in out.splitlines() + ["@"]:
        if line.startswith("@"):
            blobs = {}
        elif line.startswith(":"):  # ":100644 100644 OLD NEW M\tpath"
            meta, path = line.split("\t", 1)
            old, new = meta.split()[2:4]
            blobs[path] = (old, new)
        elif line.startswith("-\t-\t"):
            shas.extend(blobs.get(line[4:], ()))
    sizes = blob_sizes(shas)
    return text + sum(sizes.get(s, 0) for s in shas)


def packed_bytes(base: str) -> int:
    pack = subprocess.run(["git", "pack-objects", "--revs", "--stdout", "-q"], input=f"HEAD\n^{base}\n".encode(),
                          capture_output=True, check=True).stdout
    return len(pack)


def pending_bytes(paths: list[str]) -> tuple[int, int]:
    """(diff bytes, new bytes) of committing the working tree's changes under ``paths`` now: each changed
    file's size in HEAD plus its size on disk (the same upper bound as for a committed binary change)."""
    if not paths:
        return 0, 0
    out = git("status", "--porcelain", "-z", "--no-renames", "--untracked-files=all", "--", *paths).decode()
    diff = new = 0
    for entry in filter(None, out.split("\0")):
        path = entry[3:]
        on_disk = os.path.getsize(path) if os.path.isfile(path) else 0
        try:
            in_head = int(git("cat-file", "-s", f"HEAD:{path}").decode())
        except subprocess.CalledProcessError:
            in_head = 0
        diff += on_disk + in_head
        new += on_disk
    return diff, new


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.error = lambda msg: (print(f"submission_size: {msg}", file=sys.stderr), sys.exit(2))  # one line, exit 2
    ap.add_argument("--base", help="the session's landed commit (default: the file logs/landed-base)")
    ap.add_argument("--with", dest="paths", nargs="+", default=[], metavar="PATH",
                    help="also count committing the working tree's changes under these paths")
    ap.add_argument("--max-diff-mib", type=float, default=DIFF_LIMIT_MIB)
    ap.add_argument("--max-pack-mib", type=float, default=PACK_LIMIT_MIB)
    a = ap.parse_args(argv)
    base = a.base
    if base is None:
        try:
            with open(os.path.join(git("rev-parse", "--show-toplevel").decode().strip(), "logs", "landed-base")) as fh:
                base = fh.read().strip()
        except (OSError, subprocess.CalledProcessError):
            print("submission_size: no --base and no logs/landed-base (write it at the session's start: "
                  "git rev-parse HEAD > logs/landed-base)", file=sys.stderr)
            return 2
    try:
        base = git("rev-parse", "--verify", "-q", f"{base}^{{commit}}").decode().strip()
    except subprocess.CalledProcessError:
        print(f"submission_size: base '{base}' is not a commit of this repository", file=sys.stderr)
        return 2
    n = len(git("rev-list", f"{base}..HEAD").split())
    diff, pack = committed_diff_bytes(base), packed_bytes(base)
    extra_diff, extra_new = pending_bytes(a.paths)
    # git compresses a checkpoint's floats hardly at all: the new bytes stand for their packed size
    diff_total, pack_total = diff + extra_diff, pack + extra_new
    line = (f"submission since {base[:12]}: {n} commit(s), packed {pack / MIB:.1f} MiB, diffs {diff / MIB:.1f} MiB "
            f"(limits {PACK_LIMIT_MIB} / {DIFF_LIMIT_MIB})")
    if a.paths:
        line += f"; with {' '.join(a.paths)}: packed {pack_total / MIB:.1f}, diffs {diff_total / MIB:.1f} MiB"
    print(line)
    over = diff_total > a.max_diff_mib * MIB or pack_total > a.max_pack_mib * MIB
    if over:
        print(f"submission_size: over the maxima ({a.max_pack_mib:g} MiB packed, {a.max_diff_mib:g} MiB diffs)")
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
