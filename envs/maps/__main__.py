"""``python -m envs.maps [NAME ...] [--out DIR]``: paint the shipped maps again (default: all of them, into
the package's folder, where :func:`envs.maps.path` finds them) and print each file's path and size."""

from __future__ import annotations

import argparse

from envs.maps import NAMES, write


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m envs.maps", description=(
        "Paint the shipped race maps from their generators (deterministic) and save them as PNGs."))
    parser.add_argument("names", nargs="*", metavar="NAME", help=f"maps to paint (default: all: {', '.join(NAMES)})")
    parser.add_argument("--out", metavar="DIR", default=None, help="folder to write to (default: the package's)")
    args = parser.parse_args(argv)
    unknown = [name for name in args.names if name not in NAMES]
    if unknown:
        parser.error(f"unknown map {unknown[0]!r}; the shipped maps are {', '.join(NAMES)}")
    for name in args.names or NAMES:
        out = write(name, args.out)
        print(f"{name}: wrote {out} ({out.stat().st_size / 1024:.1f} KiB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
