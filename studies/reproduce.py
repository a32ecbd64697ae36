"""``make reproduce``: run every study, then write ``results/REPORT.md`` and ``results/REPORT.html``.

Quick mode (``make reproduce QUICK=1``) runs every study at small sizes and writes under
``results/_quick/`` (not committed). The report is short enough to read in ten minutes: the claim-by-claim
summary first (each study writes ``claims.json``), then per study its main message (the first paragraph
and first table of its generated README), its key figure, links to its full tables and figures, the
commit its results were made at (noting when the code has changed since), and provenance.
"""

import argparse
import importlib
import json
import sys
import time

from meshfree.provenance import provenance
from studies.output import REPO, atomic_write_text, results_dir, write_json

STUDIES = ["kalman", "fiber_fitting", "snake", "lv_tracking", "lv_motion", "tradeoff", "extremes"]
TITLES = {"kalman": "Two-material Kalman motion recovery (Tables 1-2, Fig. 7)",
          "fiber_fitting": "Fibre-orientation fitting (Fig. 2)",
          "snake": "Annulus GVF-snake segmentation (Fig. 3)",
          "lv_tracking": "3D left-ventricle tracking through images (Fig. 4)",
          "lv_motion": "3D left-ventricle motion and strain recovery (Figs. 8-10)",
          "tradeoff": "Speed-accuracy trade-off",
          "extremes": "Stability at the extremes",
          "performance": "Performance benchmark (make bench; its last run)"}


# the figure each study shows in the report (the rest are linked); a missing file is skipped
KEY_FIGURES = {"kalman": "grid.png", "fiber_fitting": "fig2.png", "snake": "fig3.png", "lv_tracking": "fig4.png", "lv_motion": "bullseye.png",
               "tradeoff": "pareto.png",
               "extremes": "poisson.png", "performance": None}
MAX_TABLE_ROWS = 15
# the code each study's results depend on: the library, both backends, the shared study modules, its own folder
SHARED_CODE = ["meshfree", "fem_reference", "studies/config.py", "studies/output.py", "studies/verdicts.py"]


def lead(readme):
    """The first paragraph after a README's title (its main message) and its first table, cut to
    MAX_TABLE_ROWS rows."""
    blocks = [b.strip() for b in readme.split("\n\n") if b.strip()]
    blocks = [b for b in blocks if not b.startswith("# ")]
    text = [blocks[0]] if blocks else []
    table = next((b for b in blocks[1:] if b.startswith("|") and b.count("\n") >= 2), None)
    if table is not None:
        rows = table.split("\n")
        if len(rows) > MAX_TABLE_ROWS + 2:
            rows = rows[:MAX_TABLE_ROWS + 2] + [f"| ... {len(rows) - 2 - MAX_TABLE_ROWS} more rows in the study's README |"]
        text.append("\n".join(rows))
    return "\n\n".join(text)


def code_changed_since(commit, name):
    """True when the library or the study's code differs between ``commit`` (a results' provenance) and
    the working tree; None when git cannot tell."""
    import subprocess
    if not commit or commit == "unknown":
        return None
    base = commit.split("+")[0]
    paths = SHARED_CODE + [f"studies/{name}"]
    try:
        p = subprocess.run(["git", "-C", str(REPO), "diff", "--quiet", base, "--", *paths], capture_output=True,
                           timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return {0: False, 1: True}.get(p.returncode) if not commit.endswith("+dirty") else True


def study_section(name, folder, seconds):
    lines = [f"## {TITLES.get(name, name)}", ""]
    readme = folder / "README.md"
    if not readme.exists():
        return lines + ["(no output: the study did not run)", ""]
    lines += [lead(readme.read_text()), ""]
    figure = KEY_FIGURES.get(name)
    if figure and (folder / figure).exists():
        lines += [f"![{name}: {figure[:-4]}]({name}/{figure})", ""]
    tables = sorted(p.name for p in folder.glob("*.csv"))
    figures = sorted(p.name for p in folder.glob("*.png") if p.name != figure)
    lines += [f"Full report: [{name}/README.md]({name}/README.md). Tables: "
              + ", ".join(f"[{t}]({name}/{t})" for t in tables) + "."
              + (" Figures: " + ", ".join(f"[{f}]({name}/{f})" for f in figures) + "." if figures else "")]
    prov = folder / "provenance.json"
    if prov.exists():
        commit = json.loads(prov.read_text()).get("commit", "unknown")
        changed = code_changed_since(commit, name)
        note = {True: " **The library or this study's code has changed since: rerun it to update.**",
                False: "", None: ""}[changed]
        lines += ["", f"Made at commit `{commit[:12]}`" + (f", in {seconds:.1f} s." if seconds is not None else ".")
                  + note]
    return lines + [""]


def write_report(root, ran, quick):
    for name in STUDIES:                  # run times of studies not run in this call: from their last run
        path = root / name / "runtime.json"
        if name not in ran and path.exists():
            data = json.loads(path.read_text())         # {"seconds": ...} or {"timings": {"seconds": ...}, ...}
            seconds = data.get("seconds", data.get("timings", {}).get("seconds"))
            if seconds is not None:
                ran[name] = seconds
    claims = []
    for name in STUDIES:
        path = root / name / "claims.json"
        if path.exists():
            claims += json.loads(path.read_text())
    prov = provenance(parameters={"quick": quick, "studies": STUDIES}, timestamp=True)
    lines = ["# Reproduction report: A Meshfree Representation for Cardiac Medical Image Computing", "",
             f"Generated by `make reproduce{' QUICK=1' if quick else ''}` on {prov['utc']} at commit "
             f"`{prov['commit']}`." + (" **Quick mode: small sizes, not the committed results.**" if quick else ""), "",
             "Each claim of the paper, what this reproduction measured, and the verdict by the rule its study "
             "states before the numbers. One section per study follows: its main message, its key figure, and "
             "links to the full tables.", "",
             "## Where the paper's claims hold", "",
             "| study | claim | paper | this reproduction | verdict |", "|---|---|---|---|---|"]
    for c in claims:
        lines.append(f"| {c['study']} | {c['claim']} | {c['paper']} | {c['ours']} | **{c['verdict']}** |")
    lines += ["", "Modelling choices where the paper is silent or garbled: `docs/modelling.md` in the repository, "
              "and each study's `config.toml` and README.", ""]
    for name in STUDIES:
        lines += study_section(name, root / name, ran.get(name))
    if (root / "performance" / "README.md").exists():        # written by make bench, not by make reproduce
        lines += study_section("performance", root / "performance", None)
    v = prov["versions"]
    lines += ["## Provenance", "",
              f"- commit `{prov['commit']}`",
              f"- numpy {v.get('numpy')}, scipy {v.get('scipy')}, dolfinx {v.get('dolfinx')}, gmsh {v.get('gmsh')}, "
              f"petsc4py {v.get('petsc4py')}, python {v.get('python')}",
              f"- machine: {prov['machine']['platform']}, {prov['machine']['cpus']} CPUs"
              + (f", {prov['machine']['os'].get('pretty_name')}" if prov["machine"].get("os") else "")
              + (f" ({cpu['model']}; {', '.join(cpu['simd']) or 'no FMA/AVX2'}: tables are byte-identical for the "
                 f"same seeds on one CPU, and may differ in the last digits on another)"
                 if (cpu := prov["machine"].get("cpu")) else ""),
              "- seeds: in each study's `config.toml` and `provenance.json`",
              "- run time per study: " + ", ".join(f"{k} {ran[k]:.1f} s" for k in STUDIES if k in ran), ""]
    text = "\n".join(lines) + "\n"
    atomic_write_text(root / "REPORT.md", text)
    import markdown
    html = markdown.markdown(text, extensions=["tables"])
    atomic_write_text(root / "REPORT.html", "<!DOCTYPE html>\n<html><head><meta charset='utf-8'><title>Reproduction report"
                      "</title><style>body{font-family:sans-serif;max-width:70em;margin:auto}table{border-collapse:"
                      "collapse}td,th{border:1px solid #ccc;padding:2px 6px}img{max-width:100%}</style></head><body>\n"
                      + html + "\n</body></html>\n")


def record_seconds(path, seconds):
    """Put the run time as timed here into the study's runtime.json as "seconds", keeping what the study
    wrote there (its own phases)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        data = {}
    data = data if isinstance(data, dict) else {}
    data["seconds"] = seconds
    write_json(data, path)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m studies.reproduce")
    parser.add_argument("--quick", action="store_true", help="small sizes, written under results/_quick/")
    parser.add_argument("--bench", action="store_true", help="run the performance benchmark instead")
    parser.add_argument("--only", nargs="+", choices=STUDIES, help="run only these studies (report still built)")
    args = parser.parse_args(argv)
    if args.bench:
        module = importlib.import_module("studies.performance")
        code = module.main(["--quick"] if args.quick else [])
        if not args.quick:                    # the report quotes the benchmark's README: keep it current
            write_report(REPO / "results", {}, False)
        return code
    ran, missing, failed = {}, [], []
    for name in args.only or STUDIES:
        try:
            module = importlib.import_module(f"studies.{name}")
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith(f"studies.{name}"):
                missing.append(name)
                continue
            raise
        print(f"== {name}", flush=True)
        start = time.perf_counter()
        code = module.main(["--quick"] if args.quick else [])
        ran[name] = time.perf_counter() - start
        if code != 0:
            failed.append(name)                # its previous results stay as they were
        else:
            record_seconds(results_dir(name, args.quick) / "runtime.json", ran[name])
    root = results_dir("", args.quick) if args.quick else REPO / "results"
    write_report(root, ran, args.quick)
    for name, seconds in ran.items():
        print(f"ran {name} in {seconds:.1f} s")
    if missing:
        print("not implemented yet (no study package): " + ", ".join(missing))
    for name in failed:
        print(f"FAILED {name}")
    print(f"report: {root / 'REPORT.md'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
