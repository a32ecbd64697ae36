"""Safe evaluation of the scene's expression strings (loads, constraints).

An expression is a Python-syntax arithmetic formula in the coordinates ``x, y, z`` and time ``t``,
e.g. ``"0.01*x"`` or ``"-P*y/(6*E*I)"`` when constants are passed in. It is parsed with :mod:`ast`
and only numbers, the names above, named constants, arithmetic operators and a fixed set of math
functions are accepted; anything else (attribute access, subscripts, calls of other names, lambdas,
strings, comprehensions) raises :class:`ExpressionError`. Nothing is passed to ``eval``.
"""

import ast
import math
import operator

import numpy as np

from ..errors import ExpressionError


_FUNCTIONS = {
    "sin": np.sin, "cos": np.cos, "tan": np.tan, "exp": np.exp, "log": np.log, "sqrt": np.sqrt,
    "abs": np.abs, "arctan2": np.arctan2, "atan2": np.arctan2, "arctan": np.arctan, "atan": np.arctan,
    "arcsin": np.arcsin, "arccos": np.arccos, "sinh": np.sinh, "cosh": np.cosh, "tanh": np.tanh,
    "minimum": np.minimum, "maximum": np.maximum, "where": np.where,
}
# the number of arguments each function takes (NumPy's ufuncs also accept an ``out`` array, which would
# let an expression overwrite the coordinates)
_ARITY = {name: 1 for name in _FUNCTIONS}
_ARITY.update(arctan2=2, atan2=2, minimum=2, maximum=2, where=3)
_CONSTANTS = {"pi": math.pi, "e": math.e}
_VARIABLES = ("x", "y", "z", "t")
_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv, ast.Pow: operator.pow, ast.Mod: operator.mod}
_UNARY = {ast.UAdd: operator.pos, ast.USub: operator.neg}
_COMPARE = {ast.Lt: operator.lt, ast.LtE: operator.le, ast.Gt: operator.gt, ast.GtE: operator.ge}
_MAX_LENGTH = 2000
_MAX_DEPTH = 100          # nesting of operators and calls (Python's parser and evaluator recurse)


class Expression:
    """A compiled scalar expression ``f(x, y, z, t)`` evaluated on arrays of points.

    ``Expression(text)(points, t)`` with points (n_points, dim) returns (n_points,).
    """

    def __init__(self, text, constants=None, *, key=None, source=None):
        if not isinstance(text, str):
            raise ExpressionError(f"expression must be a string, got {type(text).__name__}", key=key, source=source)
        if len(text) > _MAX_LENGTH:
            raise ExpressionError("expression too long", key=key, source=source)
        self.text = text
        self._shown = repr(text) if len(text) <= 60 else repr(text[:57]) + "..."
        self.constants = dict(_CONSTANTS, **(constants or {}))
        self._key, self._source = key, source
        try:
            tree = ast.parse(text.strip(), mode="eval")
        except SyntaxError as exc:
            raise ExpressionError(f"cannot parse expression {self._shown}: {exc.msg}", key=key, source=source) from None
        except (RecursionError, MemoryError):
            self._fail(f"nested more than {_MAX_DEPTH} levels deep")
        self._tree = tree.body
        self._check(self._tree)

    def _fail(self, what):
        raise ExpressionError(f"unsafe or unsupported expression {self._shown}: {what}",
                              key=self._key, source=self._source)

    def _check(self, node, depth=0):
        if depth > _MAX_DEPTH:
            self._fail(f"nested more than {_MAX_DEPTH} levels deep")
        depth += 1
        if isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                self._fail(f"literal {node.value!r} is not a number")
        elif isinstance(node, ast.Name):
            if node.id not in _VARIABLES and node.id not in self.constants:
                self._fail(f"unknown name {node.id!r}")
        elif isinstance(node, ast.BinOp):
            if type(node.op) not in _BINARY:
                self._fail(f"operator {type(node.op).__name__} not allowed")
            self._check(node.left, depth)
            self._check(node.right, depth)
        elif isinstance(node, ast.UnaryOp):
            if type(node.op) not in _UNARY:
                self._fail(f"operator {type(node.op).__name__} not allowed")
            self._check(node.operand, depth)
        elif isinstance(node, ast.Compare):
            if len(node.ops) != 1 or type(node.ops[0]) not in _COMPARE:
                self._fail("only single <, <=, >, >= comparisons are allowed")
            self._check(node.left, depth)
            self._check(node.comparators[0], depth)
        elif isinstance(node, ast.Call):
            if not isinstance(node.func, ast.Name) or node.func.id not in _FUNCTIONS:
                self._fail("only calls of the math functions " + ", ".join(sorted(_FUNCTIONS)) + " are allowed")
            if node.keywords:
                self._fail("keyword arguments are not allowed")
            if len(node.args) != _ARITY[node.func.id] or any(isinstance(a, ast.Starred) for a in node.args):
                self._fail(f"{node.func.id}() takes {_ARITY[node.func.id]} argument(s), got {len(node.args)}")
            for arg in node.args:
                self._check(arg, depth)
        else:
            self._fail(f"{type(node).__name__} is not allowed")

    def _eval(self, node, env):
        # every value is a NumPy float64 (array or scalar), so overflow, division by zero and complex powers
        # give inf / nan (caught by the finiteness check of __call__) instead of Python exceptions
        if isinstance(node, ast.Constant):
            return np.float64(node.value)
        if isinstance(node, ast.Name):
            return env[node.id] if node.id in env else np.float64(self.constants[node.id])
        if isinstance(node, ast.BinOp):
            return _BINARY[type(node.op)](self._eval(node.left, env), self._eval(node.right, env))
        if isinstance(node, ast.UnaryOp):
            return _UNARY[type(node.op)](self._eval(node.operand, env))
        if isinstance(node, ast.Compare):
            return np.asarray(_COMPARE[type(node.ops[0])](self._eval(node.left, env),
                                                          self._eval(node.comparators[0], env)), dtype=float)
        return _FUNCTIONS[node.func.id](*[self._eval(a, env) for a in node.args])

    def __call__(self, points, t=0.0):
        points = np.asarray(points, dtype=float)
        n = points.shape[0]
        env = {"t": np.float64(t)}
        for k, name in enumerate("xyz"):       # copies: no evaluation can write into the caller's points
            env[name] = points[:, k].copy() if k < points.shape[1] else np.zeros(n)
        with np.errstate(all="ignore"):
            out = np.broadcast_to(np.asarray(self._eval(self._tree, env), dtype=float), (n,)).copy()
        if not np.all(np.isfinite(out)):
            raise ExpressionError(f"expression {self._shown} is not finite at some points",
                                  key=self._key, source=self._source)
        return out

    def __repr__(self):
        return f"Expression({self.text!r})"


class VectorField:
    """A vector- or scalar-valued field given as a number, a vector, expression strings or a callable.

    ``field(points, t)`` returns (n_points, n_components). A callable is called as
    ``f(points, t)`` and must return (n_points, n_components) or (n_points,).
    """

    def __init__(self, value, n_components, constants=None, *, key=None, source=None):
        self.n_components = n_components
        self._callable = None
        if callable(value) and not isinstance(value, (str, list, tuple)):
            self._callable = value
            self._parts = None
            return
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value] * n_components if n_components > 1 else [value]
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise ExpressionError(f"expected a number, a list of {n_components} numbers or expressions, "
                                  f"or a callable; got {type(value).__name__}", key=key, source=source)
        if len(value) != n_components:
            raise ExpressionError(f"expected {n_components} components, got {len(value)}", key=key, source=source)
        parts = []
        for v in value:
            if isinstance(v, bool):
                raise ExpressionError("booleans are not numbers", key=key, source=source)
            if isinstance(v, (int, float)):
                parts.append(float(v))
            elif isinstance(v, str):
                parts.append(Expression(v, constants, key=key, source=source))
            elif callable(v):
                parts.append(v)
            else:
                raise ExpressionError(f"component of type {type(v).__name__} is not a number or expression",
                                      key=key, source=source)
        self._parts = parts
        self.key = key

    @property
    def is_constant(self):
        return self._parts is not None and all(isinstance(p, float) for p in self._parts)

    def __call__(self, points, t=0.0):
        points = np.asarray(points, dtype=float)
        n = points.shape[0]
        if self._callable is not None:
            out = np.asarray(self._callable(points, t), dtype=float)
            out = out.reshape(n, -1)
            if out.shape[1] != self.n_components or not np.all(np.isfinite(out)):
                raise ExpressionError(f"callable must return finite ({n}, {self.n_components}) values",
                                      key=getattr(self, "key", None))
            return out
        cols = []
        for p in self._parts:
            if isinstance(p, float):
                cols.append(np.full(n, p))
            elif isinstance(p, Expression):
                cols.append(p(points, t))
            else:
                cols.append(np.broadcast_to(np.asarray(p(points, t), dtype=float), (n,)))
        return np.stack(cols, axis=1)
