"""Build the C firmware core as a shared library for this host (software in the loop).

    from hil.cbuild import build_shared, CompilerMissing
    path = build_shared()            # compiles once, then returns the cached library
    python -m hil.cbuild         # the same from a shell: prints the library's path

How it behaves: the library is named after a hash of the sources, the flags and the
compiler's path, and lives in `$XDG_CACHE_HOME/diffbot-twin` (else `~/.cache/...`;
`TWIN_FIRMWARE_CACHE` overrides), so a changed source rebuilds and an unchanged one is
not recompiled (`twin.cbuild`, which the compiled plant shares).
"""

from __future__ import annotations

import sys
from pathlib import Path

from twin.cbuild import BASE_CFLAGS, BuildFailed, CLibrary, CompilerMissing, find_compiler

__all__ = [
    "CFLAGS",
    "CORE",
    "LIBRARY",
    "BuildFailed",
    "CompilerMissing",
    "build_shared",
    "find_compiler",
    "library_path",
]


def _core_dir() -> Path:
    """The C core: installed, package data of hil (`hil/firmware_core/`); in a source
    tree, the repository's `firmware/core/` beside `hil/`."""
    here = Path(__file__).resolve().parent
    for root in (here / "firmware_core", here.parent / "firmware" / "core"):
        if (root / "fw.c").is_file():
            return root
    return here.parent / "firmware" / "core"


CORE = _core_dir()
CFLAGS = BASE_CFLAGS
LIBRARY = CLibrary("libdiffbot_fw", CORE, ("fw.c",), ("fw.h", "fw_limits.h"), cflags=CFLAGS, what="the C firmware")


def library_path(compiler: str) -> Path:
    """Where the library for these sources, flags and compiler lives (built or not)."""
    return LIBRARY.path(compiler)


def build_shared(*, force: bool = False) -> Path:
    """The core as a shared library: compiled if needed, cached otherwise.

    Raises CompilerMissing when there is no compiler, BuildFailed when it fails."""
    return LIBRARY.build(force=force)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    try:
        print(build_shared(force="--force" in args))
    except (CompilerMissing, BuildFailed) as e:
        print(f"hil.cbuild: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
