"""What the compiled kernels of ``pgpe_rl/estimators/_fused_numba.py`` are as machine code: their
numbers are checked against the torch forms in ``test_fused.py``; here, that those numbers cannot
depend on where memory lies."""

from __future__ import annotations

import re

import torch

from pgpe_rl.estimators import _fused_numba  # numba is a dependency (pyproject.toml)
from pgpe_rl.estimators._fused import fused_iw_pgpe_ob
from tests.estimators.test_fused import D64, _reuse


def test_no_vectorised_sum_of_the_compiled_kernels_waits_on_a_runtime_alias_check(gen, monkeypatch):
    """The bits of a kernel must not depend on where memory lies. A loop that stores into one
    array and reads others is vectorised behind a runtime check that they lie apart (LLVM's
    ``vector.memcheck``); where it fails the scalar loop runs, and a floating-point sum that the
    vectoriser reassociated (``fastmath`` reassoc) is then summed in another order. The chunk
    pass's loop over a row once stored z in its scratch row while summing Σ y: where malloc put
    the scratch just after a row it read, that trial's log-weights took the scalar sums, so the
    pass on 2 threads gave other bits than on 1 (seen once in CI). Each kernel, as the module
    compiles it (uncached, so that its IR can be read), at float32 and float64, whole and chunked
    records: no vector loop behind such a check carries a float reduction (a phi of float
    vectors)."""
    kernels = {f.__name__: _fused_numba.compile_kernel(f, cache=False) for f in (_fused_numba._pass, _fused_numba._whole)}
    monkeypatch.setattr(_fused_numba, "_KERNELS", dict(kernels))
    monkeypatch.setattr(_fused_numba, "_REGION", False)
    for dtype in (torch.float32, D64):
        fused_iw_pgpe_ob(*_reuse(gen, 300, 12, (2,), dtype=dtype), 2.0, None, details=True, backend="numba")
        fused_iw_pgpe_ob(*_reuse(gen, 1100, 17, (3,), dtype=dtype), 2.0, 4096, details=True, backend="numba")
    checked = 0
    for name, kernel in kernels.items():
        signatures = kernel.inspect_llvm()
        assert len(signatures) == 2, f"{name}: one signature per dtype, got {len(signatures)}"
        for sig, ir in signatures.items():
            guarded = _loops_behind_alias_checks(ir)
            bad = [check for check, reduces in guarded.items() if reduces]
            assert not bad, f"{name}{sig[:1]}: a vectorised float sum behind the alias check(s) {bad}"
            checked += len(guarded)
    assert checked >= 4, "the chunk pass's vector loops have alias checks; none found: the scan proves nothing"


def _loops_behind_alias_checks(ir: str) -> dict[str, bool]:
    """LLVM IR of one function → {``vector.memcheck`` block: whether a vector loop it leads to
    (``vector.body``) has a phi of float vectors, i.e. a reassociated sum}."""
    blocks, name = {}, None
    for line in ir.splitlines():
        head = re.match(r"^([A-Za-z0-9_.$-]+):", line)
        if head:
            name = head.group(1)
            blocks[name] = []
        elif name is not None:
            blocks[name].append(line)
    def targets(b):
        return [t for x in blocks[b] if x.strip().startswith("br ") for t in re.findall(r"label %([A-Za-z0-9_.$-]+)", x)]

    out = {}
    for check in (b for b in blocks if b.startswith("vector.memcheck")):
        # `br i1 %conflict, label %scalar, label %vector...`: the vectoriser's own blocks from the
        # second target on, up to its vector loop
        seen, todo, reduces = set(), targets(check)[-1:], False
        while todo:
            b = todo.pop()
            if b in seen or b not in blocks or not b.startswith(("vector.", "vec.")):
                continue
            seen.add(b)
            if re.fullmatch(r"vector\.body\d*", b):
                reduces |= any(re.search(r"= phi [a-z ]*<\d+ x (float|double)>", x) for x in blocks[b])
            else:
                todo += targets(b)
        assert seen, f"{check}: its vector loop was not found"
        out[check] = reduces
    return out
