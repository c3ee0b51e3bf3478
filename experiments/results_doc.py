"""Write the generated sections of ``docs/results.md`` and the README's headline table.

Each section of ``docs/results.md`` lies between ``<!-- results:NAME begin -->`` and
``<!-- results:NAME end -->`` and is replaced alone; its first line names the commit the numbers come from
and the command that made them. A section's body is the output of its command (captured), or a file the
command wrote (``--file``: the figures' ``summary.md``, a sweep's ``summary.md``). Nothing in the page is
typed by hand; a section never generated on this tree says which command fills it.

    python experiments/results_doc.py --section paper --file figures/summary.md
    python experiments/results_doc.py --section bench_plan_speed --run     # runs the registered command
    python experiments/results_doc.py --section faults -- python experiments/fault_table.py --force
    python experiments/results_doc.py --init                               # add missing sections
    python experiments/results_doc.py --headline                           # README.md's table

The commit named: for ``--file`` the last commit that changed the file if it is committed unchanged,
else ``HEAD`` (with ``+uncommitted`` when tracked files other than the generated outputs,
:data:`GENERATED_PATHS`, have changes); for a command, ``HEAD`` likewise.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DOC = ROOT / "docs" / "results.md"
README = ROOT / "README.md"
ARCHIVE = "results_0.1.md"  # the 0.1.0 README's measured results, kept verbatim beside results.md
#: Outputs of the runs themselves: their changes do not make the code that produced them "uncommitted".
GENERATED_PATHS = ("figures/", "docs/results.md", "README.md")


@dataclass(frozen=True)
class Section:
    """One generated section: its key, title, the command that makes it and the file it reads (if any)."""

    name: str
    title: str
    command: str
    file: str | None = None
    figures: tuple[str, ...] = ()  # images the command writes, shown above the table (paths from the root)


def _sweep(name: str, title: str) -> Section:
    out = f"sweeps/{name}"
    return Section(
        f"sweep_{name}",
        title,
        f"vsplan sweep --config configs/sweeps/{name}.toml --out {out} --workers 1",
        f"{out}/summary.md",
    )


def _bench(script: str, title: str) -> Section:
    return Section(f"bench_{script}", title, f"python experiments/benchmarks/{script}.py")


SECTIONS: tuple[Section, ...] = (
    Section(
        "paper",
        "The paper's cases (sec. 5)",
        "make reproduce-figures",
        "figures/summary.md",
        (
            "figures/fig5_known_target.png",
            "figures/fig6_planar.png",
            "figures/fig7_planar_20pct_error.png",
            "figures/fig4c_planned.png",
        ),
    ),
    Section("robots", "Real arms: xArm6 and Franka Panda", "make reproduce-figures", "figures/robots/summary.md"),
    Section("faults", "Faults on the paper's case", "python experiments/fault_table.py"),
    _sweep("paper_random_targets", "Sweep: the paper's displacement, random targets (projection)"),
    _sweep("rendered_paper_random_targets", "Sweep: the paper's displacement, random targets (rendered)"),
    _sweep("broad_targets", "Sweep: broad targets"),
    _sweep("broad_targets_20pct", "Sweep: broad targets, 20 % calibration error"),
    _sweep("broad_targets_noise", "Sweep: broad targets, pixel noise 0-0.5 px (projection)"),
    _sweep("broad_targets_noise_20pct", "Sweep: broad targets, pixel noise 0-0.5 px, 20 % calibration error"),
    _sweep("broad_targets_rendered", "Sweep: broad targets, rendered"),
    _sweep("broad_targets_rendered_noise", "Sweep: broad targets, rendered through the sensor model"),
    _sweep("broad_targets_rendered_aruco", "Sweep: broad targets, rendered ArUco markers"),
    _sweep("broad_targets_rendered_xarm6", "Sweep: broad targets, rendered, on the xArm6"),
    _sweep("broad_targets_rendered_panda", "Sweep: broad targets, rendered, on the Franka Panda"),
    _sweep("calibration_error", "Sweep: calibration error"),
    _sweep("optical_axis_180", "Sweep: rotations about the optical axis up to 180 deg"),
    _sweep("rotation_90_180", "Sweep: rotations of 90-180 deg"),
    _sweep("occluders", "Sweep: occluders, avoided"),
    _sweep("occluders_no_avoidance", "Sweep: occluders, not avoided"),
    _bench("plan_speed", "Benchmark: planner speed"),
    _bench("plan_joint_limits", "Benchmark: planning with joint limits"),
    _bench("plan_occlusion", "Benchmark: planning with occluders"),
    _bench("servo_speed", "Benchmark: control step, plants, rendered loop"),
    _bench("render_speed", "Benchmark: rendering"),
    _bench("sweep_scaling", "Benchmark: sweep throughput"),
)
BY_NAME = {s.name: s for s in SECTIONS}

_HEADER = """# Results

Every section below is generated: its first line names the commit its numbers come from and the command that
made them, and `experiments/results_doc.py` rewrites one section at a time (`tests/test_results_doc.py`
checks the paper's section is current against `figures/summary.md`). Timings are of a shared 2-core machine:
compare only ratios measured in one run. The 0.1.0 release's measured tables, not yet regenerated here, are
kept verbatim in [{archive}]({archive}).
"""


def begin_marker(name: str) -> str:
    return f"<!-- results:{name} begin -->"


def end_marker(name: str) -> str:
    return f"<!-- results:{name} end -->"


class SectionError(ValueError):
    """A section name that is not registered, or a document whose markers are broken."""


def _git(*args: str, strip: bool = True) -> str:
    res = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        return ""
    return res.stdout.strip() if strip else res.stdout


def source_commit(file: Path | None = None) -> str:
    """The commit the numbers come from (see the module docstring); ``"unknown"`` outside a git tree."""
    if file is not None:
        rel = str(file.resolve().relative_to(ROOT)) if file.resolve().is_relative_to(ROOT) else None
        if rel and _git("ls-files", rel) and not _git("status", "--porcelain", "--", rel):
            return _git("log", "-1", "--format=%h", "--", rel) or "unknown"
    head = _git("rev-parse", "--short", "HEAD") or "unknown"
    status = _git("status", "--porcelain", "--untracked-files=no", strip=False)  # "XY path" lines
    changed = [line[3:] for line in status.splitlines()]
    dirty = [p for p in changed if not p.startswith(GENERATED_PATHS)]
    return f"{head}+uncommitted" if dirty else head


def strip_title(text: str) -> str:
    """A generated Markdown file's body: without its first ``# `` title line, blank lines trimmed."""
    lines = text.strip("\n").split("\n")
    if lines and lines[0].startswith("# "):
        lines = lines[1:]
    return "\n".join(lines).strip("\n")


_IMAGE = re.compile(r"!\[([^\]]*)\]\(([^)\s]+)\)")


def rebase_images(body: str, file: Path) -> str:
    """``file``'s image links made relative to ``docs/``; an image the repository does not track (a sweep's
    figures outside the tree, or not committed) is left out, so the page never links a missing file."""

    def link(m: re.Match[str]) -> str:
        target = (file.parent / m.group(2)).resolve()
        if not target.is_relative_to(ROOT) or not _git("ls-files", str(target.relative_to(ROOT))):
            return ""
        return f"![{m.group(1)}](../{target.relative_to(ROOT)})"

    return re.sub(r"\n{3,}", "\n\n", _IMAGE.sub(link, body))


def file_body(file: Path) -> str:
    """A generated Markdown file as a section's body: its title dropped, its headings one level down (under
    the section's own), its images relinked (:func:`rebase_images`)."""
    body = strip_title(file.read_text())
    body = re.sub(r"^(#{2,5}) ", lambda m: "#" + m.group(1) + " ", body, flags=re.M)
    return rebase_images(body, file)


def render_section(
    section: Section, body: str | None, commit: str | None, command: str | None, source: str | None = None
) -> str:
    """The section's text between (and including) its markers; ``source``: the file the body was read from."""
    head = [begin_marker(section.name), f"## {section.title}", ""]
    if body is None:
        head += [
            f"Not generated on this tree yet: commit `none`, command `{section.command}`"
            + (
                f" (then `python experiments/results_doc.py --section {section.name} --file {section.file}`)."
                if section.file
                else f" (`python experiments/results_doc.py --section {section.name} --run`)."
            ),
            f"The 0.1.0 release's measurement is in [{ARCHIVE}]({ARCHIVE}).",
        ]
    else:
        origin = f" (from `{source}`)" if source else ""
        head += [f"Generated at commit `{commit}` by `{command}`{origin}.", ""]
        head += [f"![{Path(f).stem}](../{f})\n" for f in section.figures if (ROOT / f).exists()]
        head += [body]
    return "\n".join(head + [end_marker(section.name)])


def replace_section(doc: str, section: Section, text: str) -> str:
    """``doc`` with ``section``'s block replaced by ``text`` (appended in registry order if absent)."""
    b, e = begin_marker(section.name), end_marker(section.name)
    if doc.count(b) > 1 or doc.count(b) != doc.count(e):
        raise SectionError(f"docs/results.md: broken markers of section {section.name!r}")
    if b in doc:
        i, j = doc.index(b), doc.index(e) + len(e)
        return doc[:i] + text + doc[j:]
    later = [s for s in SECTIONS[SECTIONS.index(section) + 1 :] if begin_marker(s.name) in doc]
    if later:
        i = doc.index(begin_marker(later[0].name))
        return doc[:i] + text + "\n\n" + doc[i:]
    return doc.rstrip("\n") + "\n\n" + text + "\n"


def read_sections(doc: str) -> dict[str, str]:
    """``name -> text between the markers`` of every section in ``doc``."""
    pattern = re.compile(r"<!-- results:(\w+) begin -->\n(.*?)\n<!-- results:\1 end -->", re.S)
    return {m.group(1): m.group(2) for m in pattern.finditer(doc)}


def _load(path: Path) -> str:
    return path.read_text() if path.exists() else _HEADER.format(archive=ARCHIVE)


def write_section(
    name: str,
    body: str | None,
    commit: str | None,
    command: str | None,
    path: Path = RESULTS_DOC,
    source: str | None = None,
) -> None:
    """Replace section ``name`` of ``path`` (created with the page's header if missing)."""
    if name not in BY_NAME:
        raise SectionError(f"unknown section {name!r}; registered: {', '.join(BY_NAME)}")
    section = BY_NAME[name]
    doc = replace_section(_load(path), section, render_section(section, body, commit, command, source))
    path.write_text(doc)


def init_sections(path: Path = RESULTS_DOC) -> list[str]:
    """Add every registered section missing from ``path`` as "not generated yet"; returns their names."""
    doc = _load(path)
    added = []
    for s in SECTIONS:
        if begin_marker(s.name) not in doc:
            doc = replace_section(doc, s, render_section(s, None, None, None))
            added.append(s.name)
    path.write_text(doc)
    return added


HEADLINE_BEGIN = "<!-- results:headline begin -->"
HEADLINE_END = "<!-- results:headline end -->"

#: The paper's claims (sec. 5) and the cases of figures/summary.json that test them.
CLAIMS: tuple[tuple[str, tuple[str, ...]], ...] = (
    (
        "Classical IBVS (L at s, s* or their mean) fails on this displacement",
        ("ibvs_current", "ibvs_desired", "ibvs_mean"),
    ),
    ("PBVS fails on it too", ("pbvs",)),
    ("Without the barrier the planned features leave the image (Fig. 4c)", ("fig4c_no_repulsion",)),
    ("The planned path of a known target is followed to the goal (Fig. 5)", ("fig5_known_target",)),
    ("The same from the images alone, planar target (Fig. 6)", ("fig6_planar",)),
    ("... and with 20 % error on the intrinsics and on d* (Fig. 7)", ("fig7_planar_20pct_error",)),
)


def _outcome(m: dict) -> str:
    if m["outcome"] == "converged":
        text = (
            f"converged in {m['iterations']} frames, {m['final_translation_error_mm']:.2f} mm / "
            f"{m['final_rotation_error_deg']:.3f} deg from the goal"
        )
    else:
        text = f"{m['outcome']} after {m['iterations']} frames"
    if m.get("max_tracking_error_px") is not None:
        text += f"; plan tracked within {m['max_tracking_error_px']:.2f} px"
    if (m.get("planned_min_image_margin_px") or 0.0) < 0.0:
        text += f"; the plan leaves the image by {-m['planned_min_image_margin_px']:.1f} px"
    return text


def headline_table(summary: dict, commit: str) -> str:
    """The README's table: each claim of :data:`CLAIMS`, its cases and their measured outcome."""
    cases = {m["case"]: m for m in summary["cases"]}
    rows = ["| the paper's claim | case | measured (gantry, rendered 640x480 images, 25 Hz) |", "|---|---|---|"]
    for claim, names in CLAIMS:
        for i, name in enumerate(n for n in names if n in cases):
            rows.append(f"| {claim if i == 0 else ''} | `{name}` | {_outcome(cases[name])} |")
    if "fig6_fig7_planned_max_distance_px" in summary:
        rows.append(
            f"| The planned trajectories hardly depend on the calibration error (H1, sec. 3.2) | "
            f"Fig. 6 vs Fig. 7 plans | {summary['fig6_fig7_planned_max_distance_px']:.1f} px apart at most, "
            f"along point paths up to {summary['fig6_planned_longest_point_path_px']:.0f} px |"
        )
    return "\n".join(
        [
            *rows,
            "",
            f"Generated from `figures/summary.json` (commit `{commit}`, `make reproduce-figures`) "
            "by `python experiments/results_doc.py --headline`; every case in "
            "[docs/results.md](docs/results.md).",
        ]
    )


def write_headline(summary_json: Path = ROOT / "figures" / "summary.json", readme: Path = README) -> None:
    """Replace the README's headline block by :func:`headline_table` of ``summary_json``."""
    text = readme.read_text()
    if text.count(HEADLINE_BEGIN) != 1 or text.count(HEADLINE_END) != 1:
        raise SectionError(f"{readme}: needs one {HEADLINE_BEGIN} ... {HEADLINE_END} block")
    i, j = text.index(HEADLINE_BEGIN), text.index(HEADLINE_END) + len(HEADLINE_END)
    block = headline_table(json.loads(summary_json.read_text()), source_commit(summary_json))
    readme.write_text(text[:i] + HEADLINE_BEGIN + "\n" + block + "\n" + HEADLINE_END + text[j:])


def _run(command: list[str]) -> str:
    res = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        sys.stderr.write(res.stderr)
        raise SystemExit(f"error: `{shlex.join(command)}` exited with {res.returncode}; section not written")
    return res.stdout


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--section", help=f"one of: {', '.join(BY_NAME)}")
    ap.add_argument("--file", type=Path, help="the section's body: this generated Markdown file")
    ap.add_argument("--command", help="the command that made --file (default: the section's registered one)")
    ap.add_argument("--run", action="store_true", help="run the section's registered command, capture its stdout")
    ap.add_argument("--init", action="store_true", help="add every missing section as not generated yet")
    ap.add_argument("--headline", action="store_true", help="rewrite README.md's table from figures/summary.json")
    ap.add_argument("--doc", type=Path, default=RESULTS_DOC, help="the page (default docs/results.md)")
    ap.add_argument("cmd", nargs=argparse.REMAINDER, help="-- COMMAND ...: run it and capture its stdout")
    args = ap.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    try:
        if args.init:
            print("added: " + (", ".join(init_sections(args.doc)) or "nothing"))
        if args.headline:
            write_headline()
        if args.section is None:
            return 0 if (args.init or args.headline) else ap.error("--section, --init or --headline is required")
        if args.section not in BY_NAME:
            raise SectionError(f"--section: unknown section {args.section!r}; registered: {', '.join(BY_NAME)}")
        section = BY_NAME[args.section]
        if args.file is not None:
            if not args.file.exists():
                raise SectionError(f"--file: {args.file} does not exist (run `{section.command}` first)")
            body = file_body(args.file)
            command, commit = args.command or section.command, source_commit(args.file)
            resolved = args.file.resolve()
            source = str(resolved.relative_to(ROOT)) if resolved.is_relative_to(ROOT) else str(args.file)
        else:
            command_list = cmd or (shlex.split(section.command) if args.run else [])
            if not command_list:
                raise SectionError("give --file, --run or -- COMMAND")
            if command_list[0] == "python":
                command_list = [sys.executable, *command_list[1:]]
            body = "```text\n" + _run(command_list).strip("\n") + "\n```"
            command, commit, source = shlex.join(cmd) if cmd else section.command, source_commit(), None
        write_section(section.name, body, commit, command, args.doc, source)
    except SectionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
