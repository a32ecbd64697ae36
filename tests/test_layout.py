"""The layout keeps its rules: the README's layout table matches the tree, each package depends only on
what it may, studies use public names only, and no module imports another in a cycle."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
LAYOUT = README.split("## Layout", 1)[1].split("\n## ", 1)[0]
ROWS = re.findall(r"^\| `([^`]+)` \| (.+) \|$", LAYOUT, re.M)


def python_files(folder):
    return sorted(p for p in (ROOT / folder).rglob("*.py") if ".venv" not in p.parts)


def module_of(path):
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path):
    """The absolute names of the modules ``path`` imports (relative imports resolved), with the names
    it takes from each: [(module, [names])]."""
    mod = module_of(path)
    package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            out.append((name, [a.name for a in node.names]))
    return out


def test_the_layout_table_names_every_folder_and_module_of_the_tree():
    listed = {path.rstrip("/") for path, _ in ROWS}
    folders = {"meshfree", "fem_reference", "studies", "tests", "examples", "scripts", "docs"}
    folders |= {f"meshfree/{p.name}" for p in (ROOT / "meshfree").iterdir() if (p / "__init__.py").exists()}
    assert folders == listed, (sorted(folders - listed), sorted(listed - folders))
    for path, text in ROWS:
        assert (ROOT / path).exists(), path
        modules = set(re.findall(r"`([a-z_0-9]+\.py)`", text))
        if path.startswith("meshfree") or path == "fem_reference/":
            real = {p.name for p in (ROOT / path).glob("*.py") if p.name != "__init__.py"}
            assert modules == real, (path, sorted(real - modules), sorted(modules - real))


def test_each_package_imports_only_what_it_may():
    # the reference never depends on the method it checks; the solver layer and the scene contract
    # stand below both backends; the algorithms do not reach into a backend
    forbidden = {"fem_reference": ("meshfree.efgm",),
                 "meshfree/solvers": ("meshfree.efgm", "meshfree.scene", "fem_reference", "meshfree.tracking",
                                      "meshfree.imaging"),
                 "meshfree/scene": ("meshfree.efgm", "meshfree.solvers", "fem_reference", "meshfree.tracking",
                                    "meshfree.imaging"),
                 "meshfree/tracking": ("meshfree.efgm", "fem_reference"),
                 "meshfree/imaging": ("meshfree.efgm", "fem_reference", "meshfree.tracking")}
    bad = []
    for folder, names in forbidden.items():
        for path in python_files(folder):
            bad += [(str(path.relative_to(ROOT)), m) for m, _ in imports(path)
                    if m and any(m == n or m.startswith(n + ".") for n in names)]
    assert not bad, bad


def test_studies_import_no_private_name_of_the_library():
    bad = []
    for path in python_files("studies"):
        text = path.read_text()
        for module, names in imports(path):
            if module and module.split(".")[0] in ("meshfree", "fem_reference"):
                bad += [(path.name, module, n) for n in names if n.startswith("_")]
                bad += [(path.name, module) for part in module.split(".") if part.startswith("_")]
        aliases = {a for m, ns in imports(path) if m and m.startswith("meshfree") for a in ns} | {"meshfree"}
        bad += [(path.name, hit) for hit in re.findall(r"\b(?:%s)\.(_[A-Za-z]\w*)" % "|".join(sorted(aliases)), text)]
    assert not bad, bad


def test_no_import_cycle_between_library_modules():
    graph = {}
    for folder in ("meshfree", "fem_reference"):
        for path in python_files(folder):
            deps = set()
            for module, names in imports(path):
                if not module or module.split(".")[0] not in ("meshfree", "fem_reference"):
                    continue
                # "from package import module" imports the module
                deps |= {f"{module}.{n}" for n in names if (ROOT / (module.replace(".", "/") + f"/{n}.py")).exists()}
                deps.add(module)
            graph[module_of(path)] = deps - {module_of(path)}

    def parents(m):                      # importing a.b.c runs a/__init__ and a/b/__init__ first
        parts = m.split(".")
        return [".".join(parts[:k]) for k in range(1, len(parts))]
    # module-level cycles between leaf modules (package __init__ files re-export, so they are left out)
    leaves = {m for m in graph if not (ROOT / m.replace(".", "/") / "__init__.py").exists()}
    edges = {m: {d for d in graph[m] if d in leaves and d not in parents(m)} for m in leaves}
    state = {}

    def visit(m, stack):
        state[m] = "open"
        for d in sorted(edges[m]):
            if state.get(d) == "open":
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(d):] + [m, d]))
            if d not in state:
                visit(d, stack + [m])
        state[m] = "done"
    for m in sorted(leaves):
        if m not in state:
            visit(m, [])
    assert len(leaves) > 30, sorted(leaves)


PRODUCT = ["README.md", "docs", "meshfree", "fem_reference", "studies", "examples", "results", "Makefile", "scripts"]


def test_product_text_never_names_an_issue_number():
    hits = []
    for name in PRODUCT:
        root = ROOT / name
        files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()]
        for p in files:
            if p.suffix not in (".py", ".md", ".toml", ".txt", ".sh", ".json", "") or "_quick" in p.parts:
                continue
            try:
                text = p.read_text()
            except UnicodeDecodeError:
                continue
            hits += [(str(p.relative_to(ROOT)), m) for m in re.findall(r"\b[Ii]ssues? ?#?\d+\b|\b[Ii]ssue's\b|\bthe issue\b", text)]
    assert not hits, hits[:10]


def test_importing_the_fem_reference_does_not_load_the_efgm_backend():
    """Not only the source: at run time, the reference and the solver layer load no EFGM module."""
    import subprocess
    import sys
    code = ("import sys, fem_reference, meshfree.solvers, meshfree.scene\n"
            "print(sorted(m for m in sys.modules if m.startswith('meshfree.efgm')))\n"
            "import meshfree\n"
            "meshfree.solve\n"
            "print('meshfree.efgm.backend' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split("\n")[:2] == ["[]", "True"], out.stdout
