"""Jet arithmetic: truncated Taylor numbers as a Numba number type, so that the model's
equations (engine.model and the functions it composes) run unchanged on floats in the fast
engine and on jets in the sensitivity engine (engine.closed_loop).

A :class:`Jet` of the M = 3 sensitivity parameters alpha = (K_V, T_C, T_DL) holds
N_COMPONENTS = 10 floats: its value, its gradient d/dalpha_i (i < 3) and its Hessian
d2/dalpha_i dalpha_j (i <= j, in PAIRS order). Every operation is written out per
component at compile time, so a jet lives in registers, allocates nothing, and its value
component is computed by exactly the float operation the fast engine performs (a*b, a + b,
a/b, abs(a)**n, ...): the jets' values are the fast engine's values, bit for bit.

What the model may use on a jet: + - * / with jets, floats or ints on either side, unary
minus, ``abs``, ``math.copysign(jet, jet)``, ``jet ** float`` (a constant exponent),
``max(jet, jet)``, and comparisons, which compare values (a branch of the model is decided
on the values, and its derivatives are those of the branch taken). Two helpers keep a
function's return type the same on every path: :func:`like` (a constant as the kind of
number of its other argument) and :func:`value` (a number's value, for what is never
differentiated, such as the Dahl exponent).

A state or parameter vector of jets is a (n, N_COMPONENTS) float array seen through
:func:`jet_array`: ``y[i]`` reads row i as a jet, ``out[i] = x`` writes a jet or a float
(a constant jet) into it, and ``y.shape[0]`` is n, as on the 1-D float vector.
"""

from __future__ import annotations

import math
import operator

from numba import types
from numba.core import cgutils
from numba.extending import intrinsic, make_attribute_wrapper, models, overload, overload_attribute, register_model

#: the differentiated parameters, in params.SENSITIVITY_PARAMS order (K_V, T_C, T_DL)
M = 3
#: the Hessian's entries (i, j), i <= j, after the value and the gradient
PAIRS = tuple((i, j) for i in range(M) for j in range(i, M))
N_COMPONENTS = 1 + M + len(PAIRS)


def pair_index(i: int, j: int) -> int:
    """The component of d2/dalpha_i dalpha_j in a jet."""
    return 1 + M + PAIRS.index((min(i, j), max(i, j)))


class JetType(types.Type):
    """Numba type of a jet: a struct of one UniTuple(float64, N_COMPONENTS)."""

    def __init__(self):
        super().__init__(name=f"Jet({M})")


class JetArrayType(types.Type):
    """Numba type of a 2-D float array seen as a vector of jets."""

    def __init__(self, array: types.Array):
        self.array = array
        super().__init__(name=f"JetArray({array})")


JET = JetType()


@register_model(JetType)
class _JetModel(models.StructModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, [("c", types.UniTuple(types.float64, N_COMPONENTS))])


@register_model(JetArrayType)
class _JetArrayModel(models.StructModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, [("a", fe_type.array)])


make_attribute_wrapper(JetType, "c", "c")
make_attribute_wrapper(JetArrayType, "a", "a")


@intrinsic
def _make(typingctx, tup):
    """The jet of a tuple of N_COMPONENTS floats."""
    if not (isinstance(tup, types.UniTuple) and tup.count == N_COMPONENTS):
        return None

    def codegen(context, builder, sig, args):
        st = cgutils.create_struct_proxy(JET)(context, builder)
        st.c = args[0]
        return st._getvalue()
    return JET(tup), codegen


@intrinsic
def jet_array(typingctx, arr):
    """View a (n, N_COMPONENTS) float64 array as a vector of n jets (no copy)."""
    if not (isinstance(arr, types.Array) and arr.ndim == 2 and arr.dtype == types.float64):
        return None
    jat = JetArrayType(arr)

    def codegen(context, builder, sig, args):
        st = cgutils.create_struct_proxy(jat)(context, builder)
        st.a = args[0]
        # the view holds its own reference to the array, released with it
        context.nrt.incref(builder, arr, args[0])
        return st._getvalue()
    return jat(arr), codegen


# ----------------------------------------------------------------- generated operations

_SCALAR = (types.Float, types.Integer)
_GRADS = range(1, M + 1)
#: (component of the pair, component of alpha_i, component of alpha_j)
_PAIR_SLOTS = tuple((1 + M + q, 1 + i, 1 + j) for q, (i, j) in enumerate(PAIRS))
_ALL = range(N_COMPONENTS)


def _compile(src: str):
    ns = {"_make": _make, "math": math}
    exec(src, ns)  # noqa: S102 - source generated here from the component layout
    return ns["impl"]


def _tuple(exprs) -> str:
    return "(" + ", ".join(exprs) + ",)"


def _chain(f0: str, f1: str, f2: str) -> list[str]:
    """Components of f(x) from f, f', f'' at x's value: the chain rule to second order."""
    return [f0] + [f"{f1} * x[{i}]" for i in _GRADS] + [f"{f1} * x[{q}] + {f2} * x[{i}] * x[{j}]"
                                                        for q, i, j in _PAIR_SLOTS]


def _binary_source(op: str, ja: bool, jb: bool) -> str:
    """impl(a, b) of a jet operation; ja, jb: which operands are jets (else floats)."""
    lines = []
    if op in ("+", "-"):
        if ja and jb:
            ex = [f"x[{k}] {op} y[{k}]" for k in _ALL]
        elif ja:
            ex = [f"x[0] {op} b"] + [f"x[{k}]" for k in _ALL[1:]]
        else:
            ex = [f"a {op} y[0]"] + [(f"y[{k}]" if op == "+" else f"-y[{k}]") for k in _ALL[1:]]
    elif op == "*":
        if ja and jb:
            ex = ["x[0] * y[0]"] + [f"x[0] * y[{i}] + y[0] * x[{i}]" for i in _GRADS]
            ex += [f"x[0] * y[{q}] + y[0] * x[{q}] + x[{i}] * y[{j}] + x[{j}] * y[{i}]" for q, i, j in _PAIR_SLOTS]
        elif ja:
            ex = [f"x[{k}] * b" for k in _ALL]
        else:
            ex = [f"a * y[{k}]" for k in _ALL]
    else:  # "/"
        if jb:
            # r = a/b: r_i = (a_i - r b_i)/b, r_ij = (a_ij - r b_ij - r_i b_j - r_j b_i)/b
            num = (lambda k: f"x[{k}]") if ja else (lambda k: "a" if k == 0 else "0.0")
            lines.append(f"r0 = {num(0)} / y[0]")
            lines += [f"r{i} = ({num(i)} - r0 * y[{i}]) / y[0]" for i in _GRADS]
            lines += [f"r{q} = ({num(q)} - r0 * y[{q}] - r{i} * y[{j}] - r{j} * y[{i}]) / y[0]"
                      for q, i, j in _PAIR_SLOTS]
            ex = [f"r{k}" for k in _ALL]
        else:
            ex = [f"x[{k}] / b" for k in _ALL]
    head = (["x = a.c"] if ja else []) + (["y = b.c"] if jb else []) + lines
    return "def impl(a, b):\n" + "".join(f"    {h}\n" for h in head) + f"    return _make({_tuple(ex)})\n"


def _operands(a, b):
    """(ja, jb) where (a, b) is a jet operation's pair of types, else None."""
    ja, jb = isinstance(a, JetType), isinstance(b, JetType)
    if (ja or jb) and (ja or isinstance(a, _SCALAR)) and (jb or isinstance(b, _SCALAR)):
        return ja, jb
    return None


def _register(ops, source):
    """Overload each of ``ops`` for jet operands; ``source(ja, jb)`` is the impl's source."""
    impls = {}

    def typer(a, b):
        kinds = _operands(a, b)
        if kinds is None:
            return None
        if kinds not in impls:
            impls[kinds] = _compile(source(*kinds))
        return impls[kinds]
    for op in ops:
        overload(op)(typer)


for _ops, _symbol in (((operator.add, operator.iadd), "+"), ((operator.sub, operator.isub), "-"),
                      ((operator.mul, operator.imul), "*"), ((operator.truediv, operator.itruediv), "/")):
    _register(_ops, lambda ja, jb, symbol=_symbol: _binary_source(symbol, ja, jb))


def _compare_source(symbol, ja, jb):
    """impl(a, b) of a comparison: of the values."""
    return f"def impl(a, b):\n    return {'a.c[0]' if ja else 'a'} {symbol} {'b.c[0]' if jb else 'b'}\n"


for _op, _symbol in ((operator.lt, "<"), (operator.le, "<="), (operator.gt, ">"), (operator.ge, ">="),
                     (operator.eq, "=="), (operator.ne, "!=")):
    _register((_op,), lambda ja, jb, symbol=_symbol: _compare_source(symbol, ja, jb))


_NEG = _compile(f"def impl(a):\n    x = a.c\n    return _make({_tuple(f'-x[{k}]' for k in _ALL)})\n")
# the value as the float abs computes it (abs(-0.0) = 0.0); the slope -1 or +1 by the value
_ABS = _compile("def impl(a):\n    x = a.c\n    s = -1.0 if x[0] < 0.0 else 1.0\n"
                f"    return _make({_tuple(['abs(x[0])'] + [f's * x[{k}]' for k in _ALL[1:]])})\n")
_COPYSIGN = _compile("def impl(a, b):\n    x = a.c\n    y = b.c\n"
                     "    s = math.copysign(1.0, x[0]) * math.copysign(1.0, y[0])\n"
                     f"    return _make({_tuple(['math.copysign(x[0], y[0])'] + [f's * x[{k}]' for k in _ALL[1:]])})\n")
# a constant exponent; at a zero value a derivative whose power of x is negative (infinite
# there: |a|^(n-1) for 1 <= n < 2, the Dahl slope's own slope) is taken as 0; 0.0 ** 0.0 is
# 1.0, so x**1 keeps its slope 1 and x**2 its second derivative 2 at 0
_POW = _compile("def impl(a, b):\n    x = a.c\n"
                "    f1 = b * x[0] ** (b - 1.0) if (x[0] != 0.0 or b >= 1.0) else 0.0\n"
                "    f2 = b * (b - 1.0) * x[0] ** (b - 2.0) if (x[0] != 0.0 or b >= 2.0) else 0.0\n"
                f"    return _make({_tuple(_chain('x[0] ** b', 'f1', 'f2'))})\n")
_CONST = _compile(f"def impl(c, x):\n    return _make({_tuple(['float(c)'] + ['0.0'] * (N_COMPONENTS - 1))})\n")


@overload(operator.neg)
def _neg(a):
    if isinstance(a, JetType):
        return _NEG


@overload(abs)
def _abs(a):
    if isinstance(a, JetType):
        return _ABS


@overload(math.copysign)
def _copysign(a, b):
    if isinstance(a, JetType) and isinstance(b, JetType):
        return _COPYSIGN


@overload(operator.pow)
def _pow(a, b):
    if isinstance(a, JetType) and isinstance(b, _SCALAR):
        return _POW


@overload(max)
def _max(a, b):
    if isinstance(a, JetType) and isinstance(b, JetType):
        return lambda a, b: b if b.c[0] > a.c[0] else a  # Python's max: the first of equals


def like(c, x):
    """The constant c as x's kind of number: c itself for a float x, a constant jet for a jet."""
    return c


@overload(like)
def _like(c, x):
    if isinstance(x, JetType):
        return _CONST
    return lambda c, x: c


def value(x):
    """A number's value: x itself for a float, the value component of a jet."""
    return x


@overload(value)
def _value(x):
    if isinstance(x, JetType):
        return lambda x: x.c[0]
    return lambda x: x


# ------------------------------------------------------------------ vectors of jets

_GET = _compile(f"def impl(ja, i):\n    r = ja.a\n    return _make({_tuple(f'r[i, {k}]' for k in _ALL)})\n")
_SET_JET = _compile("def impl(ja, i, v):\n    r = ja.a\n    c = v.c\n" + "".join(f"    r[i, {k}] = c[{k}]\n" for k in _ALL))
_SET_FLOAT = _compile("def impl(ja, i, v):\n    r = ja.a\n    r[i, 0] = v\n"
                      + "".join(f"    r[i, {k}] = 0.0\n" for k in _ALL[1:]))


@overload(operator.getitem)
def _getitem(ja, i):
    if isinstance(ja, JetArrayType) and isinstance(i, types.Integer):
        return _GET


@overload(operator.setitem)
def _setitem(ja, i, v):
    if isinstance(ja, JetArrayType) and isinstance(i, types.Integer):
        if isinstance(v, JetType):
            return _SET_JET
        if isinstance(v, _SCALAR):
            return _SET_FLOAT


@overload_attribute(JetArrayType, "shape")
def _shape(ja):
    return lambda ja: ja.a.shape
