"""Short vectors for the numba kernels, lowered straight to LLVM vector instructions: numba's
auto-vectorizer does not vectorize the kernels' loops reliably.

Two widths, both one AVX2 register: 8 lanes of float32 (``F8``; int32 ``Vec("i")``; masks
``M8``) for the rasterization loops, and 4 lanes of float64 (``D4``; masks ``N4``) for the
per-Gaussian stages, which keep float64 arithmetic. Scalars broadcast; + - * / and comparisons
work lane-wise, masks combine with & | ~, ``select`` picks lane-wise.
"""
from __future__ import annotations

import operator

from llvmlite import ir
from numba import types
from numba.extending import intrinsic, models, overload, register_model

LANES = 8          # float32 / int32 lanes
DLANES = 4         # float64 lanes
_I32 = ir.IntType(32)
# kind: (LLVM element, lanes, numba scalar); "m" masks f and i vectors, "n" masks d vectors
_KINDS = {"f": (ir.FloatType(), LANES, types.float32), "i": (_I32, LANES, types.int32),
          "m": (ir.IntType(1), LANES, None), "d": (ir.DoubleType(), DLANES, types.float64),
          "n": (ir.IntType(1), DLANES, None)}
_MASK = {"f": "m", "i": "m", "d": "n"}
_LL = {k: ir.VectorType(e, n) for k, (e, n, _) in _KINDS.items()}
_ARRAY_KIND = {types.float32: "f", types.int32: "i"}


class Vec(types.Type):
    def __init__(self, kind):
        self.kind = kind
        self.lanes = _KINDS[kind][1]
        # numba interns types by name: one of its own, apart from older copies' (bench/rasterizer.py
        # imports an older revision's raster_cpu, whose 8-lane type was "vec8f", beside this one)
        super().__init__(name=f"auto3r.simd.vec{self.lanes}{kind}")


F8, M8, D4, N4 = Vec("f"), Vec("m"), Vec("d"), Vec("n")


@register_model(Vec)
class _VecModel(models.PrimitiveModel):
    def __init__(self, dmm, fe_type):
        super().__init__(dmm, fe_type, _LL[fe_type.kind])


def _kind(*tys):
    """The vector kind of an operation on ``tys`` (vectors of one kind, numbers); None if invalid."""
    kinds = {t.kind for t in tys if isinstance(t, Vec)}
    if len(kinds) != 1 or not all(isinstance(t, (Vec, types.Number, types.Boolean)) for t in tys):
        return None
    return kinds.pop()


def _shuffle(builder, a, b, idx):
    return builder.shuffle_vector(a, b, ir.Constant(ir.VectorType(_I32, len(idx)), list(idx)))


def _as_vec(context, builder, ty, val, kind):
    if isinstance(ty, Vec):
        return val
    x = context.cast(builder, val, ty, _KINDS[kind][2] or types.boolean)
    v = builder.insert_element(ir.Constant(_LL[kind], ir.Undefined), x, ir.Constant(_I32, 0))
    return _shuffle(builder, v, v, [0] * _KINDS[kind][1])


def _lanewise(pyop, result, lower):
    """A lane-wise intrinsic lower(builder, kind, x, y) on the broadcast operands, also the
    overload of ``pyop`` (if given) for vectors; result(kind): its type, None where invalid."""
    @intrinsic
    def vop(typingctx, a, b):
        k = _kind(a, b)
        res = result(k)
        if res is None:
            return None

        def codegen(context, builder, sig, args):
            x, y = (_as_vec(context, builder, t, v, k) for t, v in zip(sig.args, args))
            return lower(builder, k, x, y)
        return res(a, b), codegen

    if pyop is not None:
        @overload(pyop)
        def _ol(a, b):
            if isinstance(a, Vec) or isinstance(b, Vec):
                return lambda a, b: vop(a, b)
    return vop


_FLOAT = ("f", "d")
_ARITH = {operator.add: ("fadd", "add"), operator.sub: ("fsub", "sub"), operator.mul: ("fmul", "mul"),
          operator.truediv: ("fdiv", None)}
for _op, (_f, _i) in _ARITH.items():
    _lanewise(_op, lambda k, i=_i: Vec(k) if k in _FLOAT or (k == "i" and i) else None,
              lambda b, k, x, y, f=_f, i=_i: getattr(b, f if k in _FLOAT else i)(x, y))
for _op, _name in ((operator.and_, "and_"), (operator.or_, "or_")):
    _lanewise(_op, lambda k: Vec(k) if k in ("m", "n") else None, lambda b, k, x, y, n=_name: getattr(b, n)(x, y))
for _op, _sym in ((operator.lt, "<"), (operator.le, "<="), (operator.gt, ">"), (operator.ge, ">="),
                  (operator.eq, "=="), (operator.ne, "!=")):
    _lanewise(_op, lambda k: Vec(_MASK[k]) if k in _MASK else None,
              lambda b, k, x, y, s=_sym: b.fcmp_ordered(s, x, y) if k in _FLOAT else b.icmp_signed(s, x, y))
# min / max as compare + select (what vminps / vmaxps compute)
vmin = _lanewise(None, lambda k: Vec(k) if k in _FLOAT else None,
                 lambda b, k, x, y: b.select(b.fcmp_ordered("<", x, y), x, y))
vmax = _lanewise(None, lambda k: Vec(k) if k in _FLOAT else None,
                 lambda b, k, x, y: b.select(b.fcmp_ordered(">", x, y), x, y))


def _unary(pyop, kinds, lower):
    @intrinsic
    def vop(typingctx, a):
        if not (isinstance(a, Vec) and a.kind in kinds):
            return None
        return a(a), lambda context, builder, sig, args: lower(builder, sig.args[0].kind, args[0])

    if pyop is not None:
        @overload(pyop)
        def _ol(a):
            if isinstance(a, Vec) and a.kind in kinds:
                return lambda a: vop(a)
    return vop


def _llvm_unary(name):
    def lower(builder, kind, x):
        e, n, _ = _KINDS[kind]
        ty = _LL[kind]
        full = f"{name}.v{n}f{'32' if e == ir.FloatType() else '64'}"  # e.g. llvm.sqrt.v4f64
        fn = builder.module.globals.get(full) or ir.Function(builder.module, ir.FunctionType(ty, [ty]), full)
        return builder.call(fn, [x])
    return lower


_unary(operator.neg, _FLOAT, lambda b, k, x: b.fneg(x))
_unary(operator.invert, ("m", "n"), lambda b, k, x: b.xor(x, ir.Constant(_LL[k], [1] * _KINDS[k][1])))
vsqrt = _unary(None, _FLOAT, _llvm_unary("llvm.sqrt"))
vceil = _unary(None, _FLOAT, _llvm_unary("llvm.ceil"))
vlog = _unary(None, _FLOAT, _llvm_unary("llvm.log"))   # lane by lane (no vector libm)


@intrinsic
def select(typingctx, m, a, b):
    """Lane-wise ``a if m else b``."""
    k = _kind(a, b)
    if k not in _MASK or m != Vec(_MASK[k]):
        return None

    def codegen(context, builder, sig, args):
        x, y = (_as_vec(context, builder, t, v, k) for t, v in zip(sig.args[1:], args[1:]))
        return builder.select(args[0], x, y)
    return Vec(k)(m, a, b), codegen


def _packer(kind, accepts):
    """An intrinsic making a 4-lane vector of ``kind`` from four scalars that ``accepts``."""
    @intrinsic
    def pack(typingctx, a, b, c, d):
        if not all(accepts(t) for t in (a, b, c, d)):
            return None

        def codegen(context, builder, sig, args):
            v, scalar = ir.Constant(_LL[kind], ir.Undefined), _KINDS[kind][2]
            for i, (t, x) in enumerate(zip(sig.args, args)):
                x = context.cast(builder, x, t, scalar) if scalar else x
                v = builder.insert_element(v, x, ir.Constant(_I32, i))
            return v
        return Vec(kind)(a, b, c, d), codegen
    return pack


pack4 = _packer("d", lambda t: isinstance(t, types.Number))     # the float64 vector (a, b, c, d)
mask4 = _packer("n", lambda t: isinstance(t, types.Boolean))    # its mask (a, b, c, d) of booleans


@intrinsic
def lane(typingctx, v, i):
    """Lane i of a vector: a number, or a boolean for a mask."""
    if not isinstance(v, Vec) or not isinstance(i, types.Integer):
        return None
    res = _KINDS[v.kind][2] or types.boolean
    return res(v, i), lambda context, builder, sig, args: builder.extract_element(args[0], args[1])


def _halves(context, builder, arrty, arr, i, j, kind):
    """Pointers to arr[i:i+4] and arr[j:j+4] as 4-lane vectors."""
    data = context.make_array(arrty)(context, builder, value=arr).data
    half = ir.VectorType(_LL[kind].element, LANES // 2).as_pointer()
    return [builder.bitcast(builder.gep(data, [k], inbounds=True), half) for k in (i, j)]


def _vector_array(arr):
    return isinstance(arr, types.Array) and arr.ndim == 1 and arr.dtype in _ARRAY_KIND


@intrinsic
def vload2(typingctx, arr, i, j):
    """The vector (arr[i:i+4], arr[j:j+4]) of a 1-d float32 / int32 array (no bounds check)."""
    if not _vector_array(arr):
        return None
    k = _ARRAY_KIND[arr.dtype]

    def codegen(context, builder, sig, args):
        lo, hi = (builder.load(p, align=4) for p in _halves(context, builder, sig.args[0], *args, k))
        return _shuffle(builder, lo, hi, range(LANES))
    return Vec(k)(arr, i, j), codegen


@intrinsic
def vstore2(typingctx, arr, i, j, v):
    """arr[i:i+4], arr[j:j+4] = v (no bounds check)."""
    if not _vector_array(arr) or v != Vec(_ARRAY_KIND[arr.dtype]):
        return None
    k = _ARRAY_KIND[arr.dtype]

    def codegen(context, builder, sig, args):
        x = args[3]
        for p, idx in zip(_halves(context, builder, sig.args[0], *args[:3], k),
                          (range(LANES // 2), range(LANES // 2, LANES))):
            builder.store(_shuffle(builder, x, x, idx), p, align=4)
        return context.get_dummy_value()
    return types.none(arr, i, j, v), codegen


def _constant(values):
    @intrinsic
    def const(typingctx):
        return F8(), lambda context, builder, sig, args: ir.Constant(_LL["f"], [float(v) for v in values])
    return const


# lane offsets (column, row) of a row of 8 pixels and of a 4x2 block
row_dx, row_dy = _constant(range(8)), _constant([0] * 8)
block_dx, block_dy = _constant([0, 1, 2, 3] * 2), _constant([0] * 4 + [1] * 4)


@intrinsic
def hsum(typingctx, v):
    """Sum of the lanes, pairwise in a fixed order."""
    if v != F8:
        return None

    def codegen(context, builder, sig, args):
        x, n = args[0], LANES
        while n > 1:
            n //= 2
            x = builder.fadd(_shuffle(builder, x, x, range(n)), _shuffle(builder, x, x, range(n, 2 * n)))
        return builder.extract_element(x, ir.Constant(_I32, 0))
    return types.float32(v), codegen


@intrinsic
def count(typingctx, m):
    """Number of true lanes."""
    if not (isinstance(m, Vec) and m.kind in ("m", "n")):
        return None

    def codegen(context, builder, sig, args):
        n = sig.args[0].lanes
        return builder.ctpop(builder.zext(builder.bitcast(args[0], ir.IntType(n)), ir.IntType(64)))
    return types.int64(m), codegen

