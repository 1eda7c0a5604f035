"""Sphinx configuration of the torchrl-sileo documentation (``make docs``: warnings are errors, nitpicky).

The API reference is generated from the docstrings: one page per package (``api/<package>.rst``, written here at
each build from the package's modules, so a new module is never left out) and one for the top-level modules.
Each object is documented once, in the module that defines it; a cross-reference to a re-exported name
(``torchrl_sileo.RotationWorldModel``, ``torchrl_sileo.skills.SkillLibrary``) is resolved to that page by
:func:`_resolve_reexport`.

No intersphinx: the inventories of Python, torch, tensordict and torchrl are not on disk here, and the build
must not need the network. Names of those packages (and of the other dependencies) are therefore left as plain
text: ``nitpick_ignore_regex`` below lists them, and every other unresolved reference fails the build.
"""

from __future__ import annotations

import importlib
import inspect
import os
import pkgutil
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

import torchrl_sileo  # noqa: E402

project = "torchrl-sileo"
author = "torchrl-sileo developers"
copyright = "torchrl-sileo developers"  # noqa: A001 (sphinx's name)
release = version = torchrl_sileo.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
# docs/tutorials holds the gallery's sources; sphinx-gallery writes their pages to docs/auto_tutorials.
exclude_patterns = ["_build", "tutorials"]
html_theme = "furo"
html_title = f"torchrl-sileo {release}"
html_static_path: list[str] = []

# Markdown pages (myst): $...$ maths, heading anchors for links such as results.md#factoring.
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3

# Docstrings: Google style (Args:, Keyword Args:, Returns:, Examples:), signatures with their type hints.
napoleon_google_docstring = True
napoleon_numpy_docstring = False
# "a, b: text" entries stay one entry (as parameters fields sphinx would read "a," as a type); an Attributes
# section is a field list, not attribute objects that the fields of a NamedTuple would document twice.
napoleon_use_param = False
napoleon_use_keyword = False
napoleon_use_ivar = False
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
# An overriding method without its own docstring (``forward``) does not borrow torch's.
autodoc_inherit_docstrings = False
# A module documents what it defines (not what it imports, ``__all__`` or not): every object once.
autodoc_default_options = {"members": True, "show-inheritance": True, "ignore-module-all": True}

# Tutorials: sphinx-gallery scripts docs/tutorials/plot_*.py. They are executed by the tests, not here.
sphinx_gallery_conf = {
    "examples_dirs": "tutorials",
    "gallery_dirs": "auto_tutorials",
    "filename_pattern": r"/plot_",
    "plot_gallery": "False",
    "download_all_examples": False,
    "remove_config_comments": True,
}

nitpicky = True
_EXTERNAL = (
    "torch",
    "tensordict",
    "torchrl",
    "numpy",
    "np",
    "scipy",
    "matplotlib",
    "omegaconf",
    "hydra",
    "wandb",
    "dm_control",
    "Tensor",
    "TensorDict",
    "TensorDictBase",
    "TensorDictModule",
    "TensorDictModuleBase",
    "Figure",
    "Axes",
    "DictConfig",
    "Logger",
    "Trainer",
    "TensorSpec",
    "Composite",
    "TensorDictPrimer",
    "NestedKey",
)
# Python's own names (builtins, typing, collections.abc, pathlib, dataclasses...): no Python inventory either.
_STDLIB = (
    "builtins",
    "typing",
    "collections",
    "pathlib",
    "dataclasses",
    "enum",
    "abc",
    "logging",
    "os",
    "io",
    "functools",
    "contextlib",
    "types",
    "numbers",
    "random",
    "warnings",
    "Path",
    "Callable",
    "Iterable",
    "Iterator",
    "Sequence",
    "Mapping",
    "Any",
    "Literal",
    "Protocol",
    "NamedTuple",
    "Generator",
    "Enum",
    "optional",
    *dir(__import__("builtins")),
)
nitpick_ignore_regex = [
    # Private names (a leading underscore) are not in the reference: a docstring may name them as plain text.
    ("py:.*", r"(.*\.)?_[^.]*(\..*)?"),
    ("py:.*", rf"({'|'.join(_EXTERNAL)})(\..*)?"),
    ("py:.*", rf"({'|'.join(map(str, _STDLIB))})(\..*)?"),
]

# ---------------------------------------------------------------------------------------------------------
# The API pages: one per package, one for the top-level modules.
PACKAGES = {
    "geometry": "Sphere maps, Wahba's problem, rotations, distances and matching: pure, batched functions.",
    "world_model": "The rotation dynamics model: one rotation of the observation sphere per primitive skill.",
    "latent": "Rotations over a learned latent space: the learned sphere embedding, generators, loss and trainer.",
    "skills": "The skill graph, k-medoids clustering, the SkillPruner transform and Algorithm 1.",
    "planners": "Planning over sequences of skills.",
    "agents": "TD-MPC2 assembled from torchrl, the SILEO agent and the online trainer.",
    "plotting": "The figures and tables of the recipes.",
}
TOP_LEVEL = ("config", "embedding", "envs", "factoring", "imagination", "objectives", "transfer")


def _modules(package: str) -> list[str]:
    module = importlib.import_module(f"torchrl_sileo.{package}")
    names = [info.name for info in pkgutil.iter_modules(module.__path__) if not info.name.startswith("_")]
    return [f"torchrl_sileo.{package}.{name}" for name in sorted(names)]


def _page(title: str, intro: str | None, modules: list[str]) -> str:
    lines = [title, "=" * len(title), ""]
    if intro is not None:
        lines += [f".. automodule:: {intro}", "   :no-members:", ""]
    for name in modules:
        lines += [name, "-" * len(name), "", f".. automodule:: {name}", ""]
    return "\n".join(lines)


def _write_if_changed(path: Path, text: str) -> None:
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


def _write_api_pages() -> None:
    api = DOCS / "api"
    api.mkdir(exist_ok=True)
    for package in PACKAGES:
        name = f"torchrl_sileo.{package}"
        _write_if_changed(api / f"{package}.rst", _page(name, name, _modules(package)))
    _write_if_changed(
        api / "top_level.rst",
        _page("Top-level modules", None, [f"torchrl_sileo.{name}" for name in TOP_LEVEL]),
    )


_write_api_pages()

# ---------------------------------------------------------------------------------------------------------
# The results: benchmarks/RESULTS.md and the reports it links, as pages under results/ (written here at each
# build, so that benchmarks/ stays the one copy). Their relative links are mended for the site: a linked
# Markdown report becomes a page, any other file of benchmarks/ a download, a folder its path in the repository.
_LINK = re.compile(r"(?<!!)\[([^\]]*)\]\(([^)\s]+)\)")


def _results_link(source: Path, text: str, target: str, queue: list[Path]) -> str:
    if re.match(r"[a-z]+:", target) or target.startswith("#"):
        return f"[{text}]({target})"
    path, _, anchor = target.partition("#")
    linked = (source.parent / path).resolve()
    if linked.suffix == ".md" and linked.is_file():
        queue.append(linked)
        if linked.name == "RESULTS.md":  # the page results/index.md
            target = str(Path(path).with_name("index.md")) + (f"#{anchor}" if anchor else "")
        return f"[{text}]({target})"
    if linked.is_file():
        out = DOCS / "results" / source.relative_to(ROOT / "benchmarks")
        rel = os.path.relpath(linked, out.parent)
        return f"{{download}}`{text.strip('`')} <{rel}>`"
    return f"{text} (`{linked.relative_to(ROOT).as_posix()}/`)"


def _write_results_pages() -> None:
    root = ROOT / "benchmarks"
    queue, done = [root / "RESULTS.md"], set()
    while queue:
        source = queue.pop()
        if source in done:
            continue
        done.add(source)
        text = source.read_text()
        text = _LINK.sub(lambda m, s=source: _results_link(s, m.group(1), m.group(2), queue), text)
        if not text.lstrip().startswith("# "):
            text = f"# {source.relative_to(ROOT).as_posix()}\n\n{text}"
        rel = source.relative_to(root)
        if source.name == "RESULTS.md":
            rel = rel.with_name("index.md")
        out = DOCS / "results" / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        _write_if_changed(out, text)
    reports = sorted(p.relative_to(root).with_suffix("").as_posix() for p in done if p.name != "RESULTS.md")
    index = DOCS / "results" / "index.md"
    toctree = "\n".join(["", "```{toctree}", ":hidden:", "", *reports, "```", ""])
    _write_if_changed(index, index.read_text() + toctree)


_write_results_pages()


def _resolve_reexport(app, env, node, contnode):
    """Resolve a reference to a re-exported name to the object's documentation in its defining module."""
    if node.get("refdomain") != "py":
        return None
    target = node["reftarget"]
    candidates = [target]
    module, cls = node.get("py:module"), node.get("py:class")
    if module and not target.startswith("torchrl_sileo"):
        if cls:
            inherited = _external_member(module, cls, target)
            if inherited:
                return contnode  # a member inherited from torch or torchrl: plain text
        parts = module.split(".")
        candidates[:0] = [".".join([*parts[:cut], target]) for cut in range(len(parts), 0, -1)]
    domain = env.get_domain("py")
    for candidate in candidates:
        if not candidate.startswith("torchrl_sileo"):
            continue
        canonical = _canonical(candidate)
        if canonical is None or canonical == target:
            continue
        found = domain.resolve_xref(
            env, node["refdoc"], app.builder, node["reftype"], canonical, node, contnode
        )
        if found is not None:
            return found
        found = domain.resolve_any_xref(env, node["refdoc"], app.builder, canonical, node, contnode)
        if found:
            return found[0][1]
    return None


def _external_member(module: str, cls: str, member: str) -> bool:
    """Whether ``member`` of the class ``module.cls`` is defined outside the reference.

    That is by torch or torchrl (``reset``), or by a private base of ours (``set_keys``, from ``_keys``).
    """
    try:
        owner = getattr(importlib.import_module(module), cls.split(".")[0])
    except (ImportError, AttributeError):
        return False
    for base in inspect.getmro(owner) if inspect.isclass(owner) else ():
        if member.split(".")[0] in vars(base):
            modules = base.__module__.split(".")
            return modules[0] != "torchrl_sileo" or any(m.startswith("_") for m in modules)
    return False


def _canonical(dotted: str) -> str | None:
    """``module.qualname[.rest]`` of the object a dotted name reaches by imports and attributes, or None."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        rest = parts[cut:]
        for index, attr in enumerate(rest):
            if not hasattr(obj, attr):
                return None
            child = getattr(obj, attr)
            if inspect.isclass(child) or inspect.isfunction(child):
                obj = child
                continue
            if inspect.ismodule(child):
                obj = child
                continue
            return _join(obj, rest[index:])
        return _join(obj, [])
    return None


def _join(obj, rest: list[str]) -> str | None:
    if inspect.ismodule(obj):
        base = obj.__name__
    elif hasattr(obj, "__module__") and hasattr(obj, "__qualname__"):
        base = f"{obj.__module__}.{obj.__qualname__}"
    else:
        return None
    return ".".join([base, *rest])


def _skip_namedtuple_fields(app, what, name, obj, skip, options):
    """A NamedTuple's fields are documented by its docstring's Attributes, not again as properties."""
    if type(obj).__name__ == "_tuplegetter" or isinstance(obj, property):
        if (obj.__doc__ or "").startswith("Alias for field number"):
            return True
    return None


def _readable_factory_defaults(app, what, name, obj, options, signature, return_annotation):
    """A dataclass field's ``=<factory>`` default reads ``=...``: sphinx cannot parse ``<factory>``, and would
    split the signature at every comma (``dict[str, Any]`` included)."""
    if signature and "<factory>" in signature:
        return signature.replace("<factory>", "..."), return_annotation
    return None


def setup(app):
    app.connect("missing-reference", _resolve_reexport)
    app.connect("autodoc-skip-member", _skip_namedtuple_fields)
    app.connect("autodoc-process-signature", _readable_factory_defaults)
