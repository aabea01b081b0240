"""
The layering of uwb_relpose, read from its sources with `ast`, and its old flat paths.

Layers, lowest first, as uwb_relpose/__init__.py lists them ("each layer imports only the ones
below it"): kernels < core < tracking < data < tools < ros. A checker takes {path: source}, so
a planted violation shows that it can fail. A violation in the package is in KNOWN: its test
xfails naming it, and fails on any other violation or once a known one is fixed.
"""

import ast
from functools import lru_cache
import json
import os
from pathlib import Path
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[1]
LAYERS = ('kernels', 'core', 'tracking', 'data', 'tools', 'ros')
ROS_ROOTS = {'rclpy', 'rcl_interfaces', 'builtin_interfaces', 'tf2_ros'}  # and *_msgs, *_srvs
MODULE_LIMIT = 700
# Kernel modules are split by idea, none over about 400 lines: 450 is that "about" (measured:
# kernels/lm.py 431, kernels/covariance.py 414, the rest under 380).
KERNEL_LIMIT = 450
# Imports in a function that run up a layer and that the docs allow: (path, target) -> the
# doc saying so. There are none.
JUSTIFIED_LAZY = {}
KNOWN = {'layers': {}, 'private': {}, 'sizes': {}}   # rule -> {(path, what): violation} to fix


def package_sources():
    """Return {path relative to the repository: text} of every .py file of the package."""
    return {p.relative_to(REPO).as_posix(): p.read_text()
            for p in sorted((REPO / 'uwb_relpose').rglob('*.py'))}


def module_of(path):
    """Return the dotted module name of a source path (a package for its __init__.py)."""
    parts = path[:-3].split('/')
    return '.'.join(parts[:-1] if parts[-1] == '__init__' else parts)


def layer_of(module):
    """Return the index of a module's layer in LAYERS, or None for a top-level module."""
    parts = module.split('.')
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[1] in LAYERS else None


def imports(path, tree, modules):
    """Yield (line, module, name or None, in a function, (name, module) it binds or None)."""
    here = module_of(path)
    package = here.split('.') if path.endswith('__init__.py') else here.split('.')[:-1]

    def visit(node, nested):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.split('.')[0] == 'uwb_relpose':
                        bind = (a.asname, a.name) if a.asname else ('uwb_relpose',) * 2
                        yield child.lineno, a.name, None, nested, bind
            elif isinstance(child, ast.ImportFrom):
                base = child.module.split('.') if child.module else []
                if child.level:   # relative: from the package, up level - 1
                    base = package[:len(package) - child.level + 1] + base
                for a in child.names if base[:1] == ['uwb_relpose'] else ():
                    base_name, sub = '.'.join(base), '.'.join(base + [a.name])
                    if sub in modules:
                        yield child.lineno, sub, None, nested, (a.asname or a.name, sub)
                    else:
                        yield child.lineno, base_name, a.name, nested, None
            yield from visit(child, nested or isinstance(
                child, (ast.FunctionDef, ast.AsyncFunctionDef)))
    yield from visit(tree, False)


@lru_cache(maxsize=None)
def parse(path, source):
    """Return the ast of a source (parsed once: the machine is slow)."""
    return ast.parse(source, path)


def parsed(sources):
    """Return ([(path, tree)], the set of module names) of {path: source}."""
    return [(p, parse(p, s)) for p, s in sources.items()], set(map(module_of, sources))


def layer_violations(sources):
    """Return [((path, target), message)] of imports that run up a layer or leave the package."""
    trees, modules = parsed(sources)
    found = []
    for path, tree in trees:
        own = layer_of(module_of(path))
        for line, target, _, nested, _ in imports(path, tree, modules):
            up, why = layer_of(target), None
            if target not in modules:
                why = 'is no module of the package (an old flat path?)'
            elif own is None and up is not None:   # the top-level modules import no layer
                why = 'is a layer, imported by a top-level module'
            elif own is not None and up is None:
                why = 'is the top-level package, not a layer'
            elif own is not None and up > own and (path, target) not in JUSTIFIED_LAZY:
                why = f'is {LAYERS[up]}, above {LAYERS[own]}' + ' (in a function)' * nested
            if why:
                found.append(((path, target), f'{path}:{line}: {target} {why}'))
    return found


def import_cycles(sources):
    """Return the cycles (lists of modules) of the graph of module-level package imports."""
    trees, modules = parsed(sources)
    graph = {module_of(p): sorted({t for _, t, _, nested, _ in imports(p, tree, modules)
                                   if not nested and t in modules and t != module_of(p)})
             for p, tree in trees}
    done, stack, cycles = set(), [], []

    def dfs(node):   # depth first; an edge back into the stack closes a cycle
        stack.append(node)
        for nxt in graph[node]:
            if nxt in stack:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in done:
                dfs(nxt)
        done.add(stack.pop())
    for node in sorted(graph):
        if node not in done:
            dfs(node)
    return cycles


def private(name):
    """Return True for a _private name (one leading underscore, not a __dunder__)."""
    return name.startswith('_') and not name.startswith('__')


def private_violations(sources):
    """Return [((path, module), message)] of private names used across modules."""
    trees, modules = parsed(sources)
    found = set()
    for path, tree in trees:
        here, bound = module_of(path), {}
        owners = (here, here.rpartition('.')[0])   # a _module is for its package, siblings
        for line, target, name, _, bind in imports(path, tree, modules):
            bound.update([bind] if bind else [])
            parts = target.split('.')
            for i in range(1, len(parts)):
                if private(parts[i]) and '.'.join(parts[:i]) not in owners:
                    found.add(((path, target), f'{path}:{line}: imports private {target}'))
            if name is not None and private(name):
                found.add(((path, target), f'{path}:{line}: imports {target}.{name}'))
        for node in ast.walk(tree):   # module._name, module.sub._name, ... on a bound module
            chain = []
            while isinstance(node, ast.Attribute):
                chain.insert(0, node.attr)
                node = node.value
            module = bound.get(node.id) if isinstance(node, ast.Name) else None
            for attr in chain if module else ():
                if f'{module}.{attr}' not in modules:
                    if private(attr) and module != here:
                        found.add(((path, module), f'{path}:{node.lineno}: uses {module}.{attr}'))
                    break
                module = f'{module}.{attr}'
    return sorted(found)


def foreign_imports(sources):
    """Return [((path, root), message)] of ROS imports outside ros, numba outside kernels."""
    found = []
    for path, tree in parsed(sources)[0]:
        layer = layer_of(module_of(path))
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [
                node.module] if isinstance(node, ast.ImportFrom) and not node.level else []
            for root in {name.split('.')[0] for name in names}:
                ros = root in ROS_ROOTS or root.endswith(('_msgs', '_srvs'))
                if (ros and layer != LAYERS.index('ros')) or (
                        root == 'numba' and layer != LAYERS.index('kernels')):
                    found.append(((path, root), f'{path}:{node.lineno}: imports {root}'))
    return found


def oversize(sources):
    """Return [((path, limit), message)] of modules longer than their limit."""
    limits = {p: KERNEL_LIMIT if p.startswith('uwb_relpose/kernels/') else MODULE_LIMIT
              for p in sources}
    return [((p, limits[p]), f'{p}: {len(s.splitlines())} lines > {limits[p]}')
            for p, s in sources.items() if len(s.splitlines()) > limits[p]]


def check(rule, found):
    """Fail on a violation not in KNOWN[rule] or on a known one fixed; xfail on known ones."""
    known = KNOWN.get(rule, {})
    new = [msg for key, msg in found if key not in known]
    assert not new, f'{rule}:\n' + '\n'.join(new)
    fixed = set(known) - {key for key, _ in found}
    assert not fixed, f'fixed, now remove from KNOWN[{rule!r}]: {sorted(fixed)}'
    if found:
        pytest.xfail(f'known {rule} violations:\n' + '\n'.join(msg for _, msg in found))


def test_no_import_runs_up_a_layer():
    """
    A layer's module imports modules of its own layer or below, even inside a function.

    The top-level modules (the lazy `__init__`, the `_moved` finder) statically import only
    each other, so that importing the package imports no layer (no numpy, numba or rclpy);
    `__init__` imports the core modules of its `_EXPORTS` by name, on first use (PEP 562).
    Every sub-package is a layer of LAYERS (a new one must be given its rank).
    """
    assert {p.parent.name for p in REPO.glob('uwb_relpose/*/__init__.py')} == set(LAYERS)
    sources = package_sources()
    lazy = {'uwb_relpose/' + m.replace('.', '/') + '.py'
            for m in table('_EXPORTS', 'uwb_relpose/__init__.py')}
    assert lazy <= set(sources) and {module_of(p).split('.')[1] for p in lazy} == {'core'}
    check('layers', layer_violations(sources))


def test_no_import_cycle():
    """The module-level imports between the package's modules form no cycle."""
    cycles = import_cycles(package_sources())
    assert not cycles, '\n'.join(' -> '.join(c) for c in cycles)


def test_no_private_name_crosses_modules():
    """No module imports or reads another's _private name; a _module: its own package only."""
    check('private', private_violations(package_sources()))


def test_rclpy_only_in_ros_numba_only_in_kernels():
    """Only ros imports rclpy (or another ROS package); only kernels imports numba."""
    check('foreign', foreign_imports(package_sources()))


def test_module_sizes():
    """No module is over MODULE_LIMIT lines, no kernels module over KERNEL_LIMIT."""
    check('sizes', oversize(package_sources()))


SYNTHETIC = {'uwb_relpose/__init__.py': 'from uwb_relpose import _moved\n',
             'uwb_relpose/_moved.py': '', 'uwb_relpose/kernels/__init__.py': '',
             'uwb_relpose/kernels/a.py': 'import math\n', 'uwb_relpose/core/__init__.py': '',
             'uwb_relpose/core/b.py': 'from ..kernels import a\n_x = __doc__ = 1\n'}


@pytest.mark.parametrize('checker, path, source', [
    (layer_violations, 'kernels/c.py', 'def f():\n    from uwb_relpose.core import b\n'),
    (layer_violations, '_lazy.py', 'import uwb_relpose.core.b\n'),
    (layer_violations, 'core/c.py', 'from uwb_relpose import solver\n'),
    (private_violations, 'core/c.py', 'from uwb_relpose.core.b import _x, __doc__\n'),
    (private_violations, 'core/c.py', 'from uwb_relpose.core import b as m\nm._x\n'),
    (private_violations, 'core/c.py', 'import uwb_relpose.core.b\nuwb_relpose.core.b._x\n'),
    (private_violations, 'core/c.py', 'from uwb_relpose import _moved\n'),
    (foreign_imports, 'core/c.py', 'from rclpy.node import Node\n'),
    (foreign_imports, 'tools/c.py', 'import numba.core\n'),
    (foreign_imports, 'data/c.py', 'from geometry_msgs.msg import Pose\n'),
    (oversize, 'tools/c.py', 'x = 1\n' * (MODULE_LIMIT + 1)),
    (oversize, 'kernels/c.py', 'x = 1\n' * (KERNEL_LIMIT + 1)),
])
def test_checker_finds_a_planted_violation(checker, path, source):
    """Each checker passes the clean synthetic package and reports the one planted violation."""
    assert checker(SYNTHETIC) == []
    found = checker({**SYNTHETIC, f'uwb_relpose/{path}': source})
    assert len(found) == 1 and found[0][1].startswith(f'uwb_relpose/{path}'), found


def test_cycle_finder_reports_the_cycle_and_ignores_function_imports():
    """A module-level cycle is reported in order; an import in a function makes no edge."""
    clean = {**SYNTHETIC, 'uwb_relpose/kernels/a.py': 'def f():\n    from . import c\n',
             'uwb_relpose/kernels/c.py': 'from uwb_relpose.kernels import a\n'}
    assert import_cycles(clean) == []
    loop = {**clean, 'uwb_relpose/kernels/a.py': 'import uwb_relpose.kernels.d\n',
            'uwb_relpose/kernels/d.py': 'from .c import x\n'}
    assert import_cycles(loop) == [['uwb_relpose.kernels.a', 'uwb_relpose.kernels.d',
                                    'uwb_relpose.kernels.c', 'uwb_relpose.kernels.a']]


def table(name, path='uwb_relpose/_moved.py'):
    """Return the literal a module assigns to `name` (MOVED, COMMANDS...), without importing."""
    tree = ast.parse((REPO / path).read_text())
    return next(ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                and getattr(n.targets[0], 'id', None) == name)


def run_python(*args):
    """Run this python with the repository first on its path (120 s at most); return it."""
    path = os.pathsep.join(filter(None, [str(REPO), os.environ.get('PYTHONPATH')]))
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True,
                          env={**os.environ, 'PYTHONPATH': path}, timeout=120)


IMPORT_OLD = """
import importlib, json, sys, warnings
out = {}
for old, new in json.loads(sys.argv[1]).items():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        mod = importlib.import_module(old)
    new = importlib.import_module(new)
    out[old] = [[str(w.message) for w in caught if issubclass(w.category, DeprecationWarning)
                 and 'uwb_relpose' in str(w.message)], mod is new is sys.modules[old],
                all(getattr(mod, k) is v for k, v in vars(new).items())]
print(json.dumps(out))
"""


def test_old_paths_import_the_new_modules_with_one_deprecation_warning():
    """
    Each old flat path of _moved.MOVED gives its new module object, with one warning.

    That is one DeprecationWarning about uwb_relpose (not a third party's), naming the new path.
    """
    moved = {f'uwb_relpose.{old}': f'uwb_relpose.{new}' for old, new in
             table('MOVED').items()}
    done = run_python('-W', 'always::DeprecationWarning', '-c', IMPORT_OLD, json.dumps(moved))
    assert done.returncode == 0, done.stderr
    got = json.loads(done.stdout)
    bad = {old: got.get(old) for old in moved if not (
        old in got and len(got[old][0]) == 1 and moved[old] in got[old][0][0] and
        f'{old} moved' in got[old][0][0] and got[old][1] and got[old][2])}
    assert not bad, bad


def test_old_command_path_runs_the_new_command_with_a_future_warning():
    """`python -m` of an old command-line path (_moved.COMMANDS) runs the new one, warning."""
    old, new = sorted(table('COMMANDS').items())[0]
    done = run_python('-m', f'uwb_relpose.{old}', '--help')
    assert done.returncode == 0, done.stderr
    assert 'FutureWarning' in done.stderr and f'uwb_relpose.{new}' in done.stderr, done.stderr
    assert done.stdout.startswith('usage:'), done.stdout
