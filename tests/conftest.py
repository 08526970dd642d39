"""Settings shared by the whole test suite."""

import base64
import re
import socket
import time
from html.parser import HTMLParser
from pathlib import Path
from types import SimpleNamespace

import pytest

# tiny with an 8^3 loop grid, one CG iteration, few IK tries and a 14-image budget (about 9 steps
# an episode): enough for the agents' plumbing and a learning signal, seconds per episode.
MICRO = {
    "recon.loop_shape": 8,
    "recon.loop_iterations": 1,
    "recon.final_shape": 8,
    "recon.iterations": 2,
    "robot.n_rolls": 2,
    "robot.n_seeds": 1,
    "acquisition.budget": 14,
}


@pytest.fixture
def micro():
    """The MICRO env overrides."""
    return dict(MICRO)


class _Page(HTMLParser):
    """The tables (rows of cell texts), images ``(alt, src)``, headings ``(level, text)`` and
    any other ``src``/``href`` of an HTML page."""

    def __init__(self):
        super().__init__()
        self.tables, self.images, self.headings, self.links = [], [], [], []
        self._cell = self._heading = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = []
        elif re.fullmatch(r"h[1-6]", tag):
            self._heading = (int(tag[1]), [])
        if tag == "img":
            self.images.append((a.get("alt"), a.get("src")))
        else:
            self.links += [a[k] for k in ("src", "href") if k in a]

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append("".join(self._cell))
            self._cell = None
        elif re.fullmatch(r"h[1-6]", tag):
            self.headings.append((self._heading[0], "".join(self._heading[1])))
            self._heading = None

    def handle_data(self, data):
        for part in (self._cell, self._heading and self._heading[1]):
            if part is not None:
                part.append(data)


def _markdown_parts(text: str):
    """The tables (rows of cell texts, backticks dropped), images ``(alt, path)`` and headings
    ``(level, text)`` of a Markdown report as ctgym writes it."""
    tables, images, headings, in_table = [], [], [], False
    for line in text.splitlines():
        if line.startswith("|"):
            if not in_table:
                tables.append([])
                in_table = True
            if not set(line) <= set("|-"):  # not the separator row
                tables[-1].append([c.replace("`", "") for c in line[2:-2].split(" | ")])
            continue
        in_table = False
        if m := re.fullmatch(r"!\[(.*)\]\((.*)\)", line):
            images.append(m.groups())
        elif m := re.fullmatch(r"(#+) (.*)", line):
            headings.append((len(m[1]), m[2].replace("`", "")))
    return tables, images, headings


@pytest.fixture
def html_matches_markdown():
    """``check(md_path, html_path)``: the HTML page holds every table, heading and figure of the
    Markdown one, in order, each figure an embedded PNG with the bytes of the Markdown's file,
    and refers to no other file. Returns the parsed page."""

    def check(md_path: Path, html_path: Path) -> _Page:
        tables, images, headings = _markdown_parts(md_path.read_text())
        page = _Page()
        page.feed(html_path.read_text())
        page.close()
        assert page.tables == tables
        assert page.headings == headings
        assert [alt for alt, _ in page.images] == [alt for alt, _ in images]
        for (_, src), (_, path) in zip(page.images, images, strict=True):
            assert src.startswith("data:image/png;base64,"), src[:40]
            data = base64.b64decode(src.split(",", 1)[1], validate=True)
            assert data.startswith(b"\x89PNG\r\n\x1a\n") and data == (md_path.parent / path).read_bytes()
        assert page.links == []
        return page

    return check


@pytest.fixture(scope="session")
def micro_session():
    """The MICRO env overrides, for session-scoped fixtures (a copy: never changed in place)."""
    return dict(MICRO)


@pytest.fixture
def refused_cleanly(capsys):
    """``check(argv, words, folder)``: ``ctgym argv`` exits 2 with one last error line holding
    every word of ``words``, and leaves ``folder``'s tree as it was."""
    from ctgym.cli import main

    def check(argv, words, folder: Path) -> None:
        before = sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse's own errors
            code = exc.code
        assert code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        for w in words:
            assert w in err, err
        assert sorted(str(p.relative_to(folder)) for p in folder.rglob("*")) == before

    return check


def _descendants(pid: int) -> list[int]:
    """The processes ``pid`` started, and theirs (from ``/proc``)."""
    children = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                children.append(int(entry.name))
    return children + [d for c in children for d in _descendants(c)]


def _running(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_for_exit(pids: list[int], seconds: float) -> list[int]:
    """The processes of ``pids`` still running after up to ``seconds``."""
    deadline = time.monotonic() + seconds
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in pids if _running(p)]


@pytest.fixture
def processes():
    """``descendants(pid)``, ``running(pid)`` and ``wait_for_exit(pids, seconds)`` (the pids still
    running after it), read from ``/proc``; the test is skipped where there is none."""
    if not Path("/proc/self/stat").exists():
        pytest.skip("finds worker processes through /proc")
    return SimpleNamespace(descendants=_descendants, running=_running, wait_for_exit=_wait_for_exit)


@pytest.fixture
def closed_port() -> int:
    """A TCP port of 127.0.0.1 nothing listens on (bound once by the OS, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
