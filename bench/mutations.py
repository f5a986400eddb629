"""Mutation check of the format layer: break a convention on purpose, in a copy, and show that the
tests catch it.

    python -m bench.mutations [--json] [--only NAME[,NAME]] [--keep]

For each mutation below the tracked files are copied to a temporary folder (with ``../shared``
linked beside it, as the tests expect), one consistent change is made there (writer and reader
together, so that our own round trips still pass), and the named test files are run on the copy
with this interpreter. A row says ``caught`` when they fail, as they must; the first row runs
them unchanged and must pass. Mutations:

* ``scene_gt R column-wise``: ``cam_R_m2c`` written and read column by column;
* ``results R column-wise``: the results CSV's ``R`` written and read column by column;
* ``scene_gt t in metres``: ``cam_t_m2c`` written and read in metres instead of mm;
* ``principal point +0.5 px``: the pyrender renderer's projection built from cx, cy without the
  half-pixel shift of OpenGL's pixel-corner convention (every GT and image moves by half a pixel).
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.report import emit, parser

REPO = Path(__file__).resolve().parent.parent

#: (name, file, [(old, new), ...], test files that must catch it)
MUTATIONS = [
    ("scene_gt R column-wise", "dltpose/bop/scene_gt.py",
     [('"cam_R_m2c": floats(self.R)', '"cam_R_m2c": floats(np.asarray(self.R).T)'),
      ('R = as_rotation(require(e, "cam_R_m2c", path, where), path, field_name(where, "cam_R_m2c"))',
       'R = as_rotation(require(e, "cam_R_m2c", path, where), path, field_name(where, "cam_R_m2c")).T')],
     ["tests/test_bop_format_pinned.py"]),
    ("results R column-wise", "dltpose/bop/results.py",
     [('np.asarray(e.R, dtype=np.float64).ravel()', 'np.asarray(e.R, dtype=np.float64).T.ravel()'),
      ('vec(4, 9).reshape(3, 3)', 'vec(4, 9).reshape(3, 3).T')],
     ["tests/test_bop_format_pinned.py"]),
    ("scene_gt t in metres", "dltpose/bop/scene_gt.py",
     [('"cam_t_m2c": floats(self.t_mm)', '"cam_t_m2c": floats(np.asarray(self.t_mm) / 1000.0)'),
      ('t = as_array(require(e, "cam_t_m2c", path, where), 3, path, field_name(where, "cam_t_m2c"))',
       't = as_array(require(e, "cam_t_m2c", path, where), 3, path, field_name(where, "cam_t_m2c")) * 1000.0')],
     ["tests/test_bop_format_pinned.py"]),
    ("principal point +0.5 px", "datagen/renderers/pyrender/renderer.py",
     [("gl_projection(self.fx, self.fy, self.cx + 0.5, self.cy + 0.5,", "gl_projection(self.fx, self.fy, self.cx, self.cy,")],
     ["tests/test_render_pyrender.py"]),
]


def _copy_tree(dst: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    for rel in files.decode().split("\0"):
        if not rel:
            continue
        src = REPO / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)


def _mutate(root: Path, file: str, edits: list[tuple[str, str]]) -> None:
    p = root / file
    text = p.read_text()
    for old, new in edits:
        if text.count(old) != 1:
            raise SystemExit(f"error: mutation no longer applies: {old!r} is not once in {file}; update bench/mutations.py")
        text = text.replace(old, new)
    p.write_text(text)


def _run_tests(root: Path, tests: list[str]) -> tuple[bool, float]:
    env = dict(os.environ, PYTHONPATH=str(root))
    env.pop("BOP_PATH", None)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests], cwd=root,
                       env=env, capture_output=True, text=True)
    return r.returncode == 0, time.perf_counter() - t0


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated mutation names (default: all)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copies (their paths are printed)")
    args = ap.parse_args()
    chosen = MUTATIONS if not args.only else [m for m in MUTATIONS if m[0] in args.only.split(",")]
    rows = []
    tests_all = sorted({t for m in chosen for t in m[3]})
    base = Path(tempfile.mkdtemp(prefix="dltpose-mutations-"))
    shared = REPO.parent / "shared"
    try:
        if shared.is_dir():
            (base / "shared").symlink_to(shared)
        for name, file, edits, tests in [("unchanged", None, [], tests_all)] + chosen:
            root = base / name.replace(" ", "_").replace("+", "p").replace(".", "")
            root.mkdir()
            _copy_tree(root)
            if file:
                _mutate(root, file, edits)
            passed, seconds = _run_tests(root, tests)
            ok = passed if file is None else not passed
            rows.append({"mutation": name, "tests": " ".join(Path(t).name for t in tests),
                         "result": ("pass" if passed else "FAIL") if file is None else ("caught" if not passed else "MISSED"),
                         "as_expected": ok, "seconds": seconds})
            if not args.keep:
                shutil.rmtree(root)
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)
        else:
            print(f"copies kept in {base}", file=sys.stderr)
    emit("format-layer mutations (each must be caught by its tests)", ["mutation", "tests", "result", "seconds"],
         rows, args.json)
    if not all(r["as_expected"] for r in rows):
        sys.exit(1)


if __name__ == "__main__":
    main()
