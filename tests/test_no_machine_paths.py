"""No tracked text file names a path of the machine it was written on: the checkout's parent
folder, the home and scratch folders its worktrees, campaigns and caches lived in. A user's
clone has none of them; a doc that names one cannot be followed, and a default that names
one writes where nobody looks. Paths inside the container images are theirs, not a machine's.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Folders of the machines this was written on (its checkout lived under /work, its scratch
# worktrees under /tmp/wt*, its groove home under /root), and this checkout's own parent.
FORBIDDEN = [r"/work/", r"/root/", r"/tmp/wt", r"/home/(?!ray\b|mlflow\b)[a-z]"]
if str(ROOT.parent) not in ("/", ""):
    FORBIDDEN.append(re.escape(str(ROOT.parent).rstrip("/") + "/"))
# A scratch folder as a default in code: a tempfile under it is fine, a fixed name is not.
CODE_SCRATCH = r"""["']/tmp/[A-Za-z0-9_.-]+"""

ALLOWED = {
    # the images' own folders: the build's scratch inside the image, deleted in the same layer
    "docker/Dockerfile.cpu", "docker/Dockerfile.cuda", "docker/Dockerfile.mlflow",
    # asserts that the images build in that scratch folder
    "tests/services/test_deploy.py",
    # this file: the patterns themselves
    "tests/test_no_machine_paths.py",
}


def tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True).stdout
    files = []
    for name in out.decode().split("\0"):
        p = ROOT / name
        if not name or name in ALLOWED or not p.is_file():
            continue
        head = p.read_bytes()[:8192]
        if b"\0" not in head:  # η files, images and archives are binary: their bytes are cited
            files.append(p)
    return files


def test_no_tracked_file_names_a_path_of_the_machine_it_was_written_on():
    files = tracked_text_files()
    assert len(files) > 100  # the scan saw the tree, not an empty listing
    pattern = re.compile("|".join(FORBIDDEN))
    hits = []
    for p in files:
        rel = p.relative_to(ROOT).as_posix()
        text = p.read_text(errors="replace")
        for n, line in enumerate(text.splitlines(), 1):
            if pattern.search(line) or (rel.endswith(".py") and not rel.startswith("tests/")
                                        and re.search(CODE_SCRATCH, line)):
                hits.append(f"{rel}:{n}: {line.strip()[:120]}")
    assert not hits, f"{len(hits)} line(s) name one machine's paths:\n" + "\n".join(hits[:40])
