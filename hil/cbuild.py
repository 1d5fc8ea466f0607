"""Build the C firmware core as a shared library for this host (software in the loop).

    from hil.cbuild import build_shared, CompilerMissing
    path = build_shared()            # compiles once, then returns the cached library
    python -m hil.cbuild         # the same from a shell: prints the library's path

How it behaves: the library is named after a hash of the sources, the flags and the
compiler's path, and lives in `$XDG_CACHE_HOME/diffbot-twin` (else `~/.cache/...`;
`TWIN_FIRMWARE_CACHE` overrides), so a changed source rebuilds and an unchanged one is
not recompiled. A build writes a temporary file and renames it into place, so two
processes building at once both end with a whole library. The compiler is `$CC`, else
the first of cc, gcc, clang on PATH. Standard library only: it runs before anything
else of the project is importable.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def _core_dir() -> Path:
    """The C core: installed, package data of hil (`hil/firmware_core/`); in a source
    tree, the repository's `firmware/core/` beside `hil/`."""
    here = Path(__file__).resolve().parent
    for root in (here / "firmware_core", here.parent / "firmware" / "core"):
        if (root / "fw.c").is_file():
            return root
    return here.parent / "firmware" / "core"


CORE = _core_dir()
SOURCES = ("fw.c",)
HEADERS = ("fw.h", "fw_limits.h")
# -ffp-contract=off: no fused multiply-add, so each f32 operation rounds as the Python
# firmware's operation order says (gcc already does this in -std=c99; clang may not)
CFLAGS = ("-shared", "-fPIC", "-O2", "-std=c99", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off")
LIB_STEM = "libdiffbot_fw"


class CompilerMissing(RuntimeError):
    """No C compiler on this machine."""


class BuildFailed(RuntimeError):
    """The compiler ran and refused the sources; the message holds its first error."""


def find_compiler() -> str | None:
    """$CC if set (and found), else cc, gcc or clang from PATH, else None."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def cache_dir() -> Path:
    env = os.environ.get("TWIN_FIRMWARE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "diffbot-twin"


def _suffix() -> str:
    return ".dylib" if sys.platform == "darwin" else ".dll" if os.name == "nt" else ".so"


def library_path(compiler: str) -> Path:
    """Where the library for these sources, flags and compiler lives (built or not)."""
    h = hashlib.sha256()
    for name in (*SOURCES, *HEADERS):
        h.update(name.encode() + b"\0" + (CORE / name).read_bytes())
    h.update(" ".join((compiler, *CFLAGS)).encode())
    return cache_dir() / f"{LIB_STEM}-{h.hexdigest()[:16]}{_suffix()}"


def build_shared(*, force: bool = False) -> Path:
    """The core as a shared library: compiled if needed, cached otherwise.

    Raises CompilerMissing when there is no compiler, BuildFailed when it fails."""
    cc = find_compiler()
    if cc is None:
        raise CompilerMissing("the C firmware needs a C compiler (cc); install gcc")
    out = library_path(cc)
    if out.exists() and not force:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.stem + ".", suffix=_suffix(), dir=out.parent)
    os.close(fd)
    cmd = [cc, *CFLAGS, "-o", tmp, *(str(CORE / s) for s in SOURCES)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            lines = [ln for ln in (r.stderr or r.stdout).splitlines() if "error" in ln] or r.stderr.splitlines()
            raise BuildFailed(f"the C firmware did not build with {cc}: {lines[0] if lines else 'no output'}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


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
