"""Run the notebooks from a fresh kernel and store them with their outputs.

    python notebooks/regenerate.py                     # every notebook
    python notebooks/regenerate.py 05_mri_cohort       # some (by name, with or without .ipynb)
    python notebooks/regenerate.py --check             # which are stale (runs nothing)

Each notebook runs in its own folder (as Jupyter runs it: ``../sample_configs`` is at hand),
from its first cell to its last, on a fresh ``python3`` kernel of the environment this runs
in (``pip install -e ".[test]"``). Its figures are stored as JPEG at 60 dpi, so that a notebook
with its outputs stays under :data:`MAX_BYTES`; this is the kernel's configuration, set here
(a temporary IPython profile), not in the notebooks: a reader who runs one gets the usual
inline PNG. The real-data notebooks read ``MRI_ANATOMY_DATA`` (default: ``../shared/data``
beside the repository, when it is there) and the variables they name.

What a stored notebook records, for :mod:`tests.test_notebooks` to check that its outputs are
those of its cells as they stand: each code cell's ``metadata.mri_anatomy.source_sha256`` (of
the source it ran), and the notebook's ``metadata.mri_anatomy`` (the package's version, the
repository's commit, the seconds it took, what was set in the environment). A notebook that
fails, or whose outputs would pass :data:`MAX_BYTES`, is not written; a written one replaces
the old file at once (a temporary file renamed), so an interrupted run leaves the old one.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
#: a stored notebook's largest size with its outputs
MAX_BYTES = 2_000_000
#: the kernel's inline figures: format and resolution (``IPython`` configuration)
KERNEL_CONFIG = """\
# pooch (through scikit-image) imports tqdm.auto, which warns in a kernel without ipywidgets
c.InteractiveShellApp.exec_lines = [
    "import warnings",
    "warnings.filterwarnings('ignore', message='IProgress not found')",
]
c.InlineBackend.figure_formats = {"jpeg"}
c.InlineBackend.rc = {"figure.dpi": 60, "savefig.dpi": 60}
c.InlineBackend.print_figure_kwargs = {"bbox_inches": "tight",
                                       "pil_kwargs": {"quality": 80, "optimize": True}}
"""
#: the environment variables that change what a notebook does, recorded when set
RECORDED_ENV = ("MRI_ANATOMY_COHORT_TRANSFERS",)


def notebooks(names=()) -> list[Path]:
    """The notebooks named (all of them when none is), in order."""
    every = sorted(HERE.glob("*.ipynb"))
    if not names:
        return every
    out = []
    for name in names:
        stem = Path(name).name.removesuffix(".ipynb")
        match = [p for p in every if p.stem == stem]
        if not match:
            raise SystemExit(f"no notebook {name!r} in {HERE} (there are "
                             f"{', '.join(p.stem for p in every)})")
        out += match
    return out


def source_sha256(source: str) -> str:
    """The digest a stored code cell records of the source it ran."""
    return hashlib.sha256(source.encode("utf-8")).hexdigest()


def needs_data(notebook) -> list[str]:
    """The folders under the data root that a notebook reads (its metadata says)."""
    return list(notebook.metadata.get("mri_anatomy", {}).get("needs_data", []))


def kernel_env(env: dict | None = None) -> dict:
    """The kernel's environment: this one, with ``MRI_ANATOMY_DATA`` defaulting to the
    shared copy beside the repository, and ``env`` on top."""
    out = dict(os.environ)
    shared = REPO.parent / "shared" / "data"
    if "MRI_ANATOMY_DATA" not in out and shared.is_dir():
        out["MRI_ANATOMY_DATA"] = str(shared)
    out.pop("MPLBACKEND", None)          # the notebooks choose inline
    out.update(env or {})
    return out


def execute(path: Path, *, env: dict | None = None, timeout: int = 3600):
    """``path`` run from its first cell to its last on a fresh kernel in its own folder:
    the executed notebook (a cell's error raises ``nbclient``'s ``CellExecutionError``)."""
    import nbclient
    import nbformat

    notebook = nbformat.read(path, as_version=4)
    with tempfile.TemporaryDirectory(prefix="mri_anatomy-ipython-") as ipython:
        profile = Path(ipython) / "profile_default"
        profile.mkdir()
        (profile / "ipython_kernel_config.py").write_text(KERNEL_CONFIG)
        client = nbclient.NotebookClient(notebook, timeout=timeout, kernel_name="python3",
                                         record_timing=False,
                                         resources={"metadata": {"path": str(path.parent)}})
        client.execute(env={**kernel_env(env), "IPYTHONDIR": ipython})
    return notebook


def coalesce_streams(outputs: list) -> list:
    """A cell's outputs as a reader sees them: the consecutive pieces of one stream joined,
    and each line's carriage returns applied (a progress bar's updates become its last state,
    one line); a stream left blank is dropped."""
    import nbformat

    out: list = []
    for output in outputs:
        if output.output_type == "stream" and out and out[-1].output_type == "stream" \
                and out[-1].name == output.name:
            out[-1].text += output.text
        else:
            out.append(output)
    kept = []
    for output in out:
        if output.output_type == "stream":
            lines = [line.rsplit("\r", 1)[-1] if "\r" in line.rstrip("\r") else
                     line.rstrip("\r") for line in output.text.split("\n")]
            text = "\n".join(lines)
            if not text.strip():
                continue
            output = nbformat.v4.new_output("stream", name=output.name, text=text)
        kept.append(output)
    return kept


def stamp(notebook, name: str, seconds: float, env: dict) -> None:
    """Record in ``notebook`` (stored as ``name``) what its outputs were made from (see the
    module's text)."""
    import mri_anatomy

    for cell in notebook.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type == "code":
            cell.metadata["mri_anatomy"] = {"source_sha256": source_sha256(cell.source)}
            cell.outputs = coalesce_streams(cell.outputs)
    try:
        commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                                capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    notebook.metadata.setdefault("mri_anatomy", {}).update(
        version=mri_anatomy.__version__, commit=commit, seconds=round(seconds),
        environment={k: env[k] for k in RECORDED_ENV if k in env},
        regenerate=f"python notebooks/regenerate.py {Path(name).stem}")


def regenerate(path: Path, *, env: dict | None = None) -> int:
    """Run ``path`` and store it with its outputs; returns its size in bytes."""
    import nbformat

    t0 = time.perf_counter()
    notebook = execute(path, env=env)
    stamp(notebook, path.name, time.perf_counter() - t0, kernel_env(env))
    problems = stale(notebook, path.name)
    if problems:
        raise SystemExit("\n".join(problems) + "\n(not written: draw fewer or smaller "
                         "figures where it is too large)")
    text = nbformat.writes(notebook) + "\n"
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return len(text.encode("utf-8"))


def stale(notebook, name: str) -> list[str]:
    """What makes a stored notebook's outputs not those of its cells as they stand (nothing:
    an empty list): a code cell edited after it ran (its recorded digest), cells not run top
    to bottom in one go (their execution counts), an error, another version of the package,
    no figure, or a size over :data:`MAX_BYTES`."""
    import mri_anatomy
    import nbformat

    again = f"run `python notebooks/regenerate.py {Path(name).stem}` and commit the notebook"
    problems = []
    version = notebook.metadata.get("mri_anatomy", {}).get("version")
    if version != mri_anatomy.__version__:
        problems.append(f"{name} was stored by mri_anatomy {version}, this is "
                        f"{mri_anatomy.__version__}")
    code = [c for c in notebook.cells if c.cell_type == "code"]
    for n, cell in enumerate(code, start=1):
        first = (cell.source.splitlines() or [""])[0]
        if cell.metadata.get("mri_anatomy", {}).get("source_sha256") != \
                source_sha256(cell.source):
            problems.append(f"{name}, code cell {n} ({first!r}...) was edited after its "
                            f"outputs were made")
        if cell.execution_count != n:
            problems.append(f"{name}, code cell {n} has execution count "
                            f"{cell.execution_count}: not run top to bottom in one go")
        if any(o.output_type == "error" for o in cell.get("outputs", [])):
            problems.append(f"{name}, code cell {n} stores an error")
    if not any(o.output_type == "display_data" and any(k.startswith("image/") for k in o.data)
               for c in code for o in c.get("outputs", [])):
        problems.append(f"{name} stores no figure")
    size = len((nbformat.writes(notebook) + "\n").encode("utf-8"))
    if size > MAX_BYTES:
        problems.append(f"{name} takes {size / 1e6:.2f} MB, over {MAX_BYTES / 1e6:.0f} MB")
    return [f"{p}: {again}" for p in problems]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("names", nargs="*", help="notebooks to run (default: all)")
    parser.add_argument("--check", action="store_true",
                        help="run nothing: say which stored notebooks are stale")
    args = parser.parse_args(argv)
    if args.check:
        import nbformat

        problems = [p for path in notebooks(args.names)
                    for p in stale(nbformat.read(path, as_version=4), path.name)]
        print("\n".join(problems) or "every notebook's outputs are those of its cells")
        return 1 if problems else 0
    for path in notebooks(args.names):
        t0 = time.perf_counter()
        print(f"{path.name} ...", end=" ", flush=True)
        size = regenerate(path)
        print(f"{time.perf_counter() - t0:.0f} s, {size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
