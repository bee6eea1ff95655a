"""The Triton kernels of the attention chain (see :mod:`._triton`); imported only where triton
is installed."""

# ruff: noqa: E501
import triton
import triton.language as tl


@triton.jit
def _rows(
    pid, R, H, N, pres_ptr, HAS_PRES: tl.constexpr, BLOCK_R: tl.constexpr, BLOCK_N: tl.constexpr
):
    rows = pid * BLOCK_R + tl.arange(0, BLOCK_R)
    cols = tl.arange(0, BLOCK_N)
    rmask = rows < R
    m = rows // (H * N)
    h = (rows // N) % H
    i = rows % N
    inb = rmask[:, None] & (cols[None, :] < N)
    allowed = inb & (cols[None, :] != i[:, None])
    if HAS_PRES:
        pres = tl.load(pres_ptr + m[:, None] * N + cols[None, :], mask=inb, other=0)
        allowed = allowed & (pres != 0)
    offs = rows[:, None] * N + cols[None, :]
    return rows, rmask, h, inb, allowed, offs


@triton.jit
def forward_kernel(
    z_ptr,
    pres_ptr,
    gamma_ptr,
    w_ptr,
    reg_ptr,
    R,
    H,
    N,
    sqrt_d,
    HAS_PRES: tl.constexpr,
    KIND: tl.constexpr,
    F64: tl.constexpr,
    BLOCK_R: tl.constexpr,
    BLOCK_N: tl.constexpr,
    MAX_EVALS: tl.constexpr,
):
    pid = tl.program_id(0)
    rows, rmask, h, inb, allowed, offs = _rows(pid, R, H, N, pres_ptr, HAS_PRES, BLOCK_R, BLOCK_N)
    cdt = tl.float64 if F64 else tl.float32
    z = tl.load(z_ptr + offs, mask=inb, other=0.0).to(cdt)
    ninf = float("-inf")
    x = tl.where(allowed, z / sqrt_d, ninf)
    n_allowed = tl.sum(allowed.to(cdt), 1)
    reg = tl.sum(tl.where(allowed, z * z, 0.0), 1) / tl.maximum(n_allowed, 1.0)
    tl.store(reg_ptr + rows, reg, mask=rmask)
    mx = tl.max(x, 1)
    alive = mx > ninf
    mxs = tl.where(alive, mx, 0.0)
    if KIND == 0:
        e = tl.where(allowed, tl.exp(x - mxs[:, None]), 0.0)
        s = tl.sum(e, 1)
        p = e / tl.maximum(s, 1.0)[:, None]  # s >= 1 on a live row (its top entry is 1)
    elif KIND == 1:
        g = tl.load(gamma_ptr + h, mask=rmask, other=1.0).to(cdt)
        u = tl.where(allowed, (x - mxs[:, None]) / g[:, None], -2.0)  # -2: never in
        inside = u > -1.0
        c = tl.sum(inside.to(cdt), 1)
        s = tl.sum(tl.where(inside, u, 0.0), 1)
        tau = tl.full([BLOCK_R], -1.0, cdt)
        changed = 1
        steps = 0
        while (changed > 0) & (steps <= BLOCK_N):
            t = (s - 1.0) / tl.maximum(c, 1.0)
            inside = u > t[:, None]
            c2 = tl.sum(inside.to(cdt), 1)
            s = tl.sum(tl.where(inside, u, 0.0), 1)
            changed = tl.max(tl.where(c2 != c, 1, 0), 0)
            tau = t
            c = c2
            steps += 1
        p = tl.where(alive[:, None], tl.maximum(u - tau[:, None], 0.0), 0.0)
    else:
        r0 = tl.where(allowed, tl.maximum((x - mxs[:, None]) * 0.5 + 1.0, 0.0), 0.0)
        d = tl.zeros([BLOCK_R], cdt)
        r = r0
        c = tl.sum((r > 0).to(cdt), 1)
        s1 = tl.sum(r, 1)
        s2 = tl.sum(r * r, 1)
        done = c <= 1.0
        evals = 1
        while (tl.min(done.to(tl.int32), 0) == 0) & (evals < MAX_EVALS):
            q = s2 - 1.0
            disc = s1 * s1 - c * q
            closed = disc >= 0
            lower = q >= 0
            t = q / tl.maximum(tl.sqrt(tl.maximum(disc, 0.0)) + s1, 1e-30)  # s1 > 0: live rows
            newton = (s2 - tl.sqrt(s2)) / tl.maximum(s1, 1e-30)
            d = tl.where(done, d, d + tl.where(closed, t, newton))
            r = tl.maximum(r0 - d[:, None], 0.0)
            c_new = tl.sum((r > 0).to(cdt), 1)
            s1 = tl.sum(r, 1)
            s2 = tl.sum(r * r, 1)
            done = done | (closed & ((c_new == c) | ((c <= 2.0) & lower)))
            c = c_new
            evals += 1
        r = tl.maximum(r0 - d[:, None], 0.0)
        p = tl.where(alive[:, None], r * r, 0.0)
    tl.store(w_ptr + offs, p, mask=inb)


@triton.jit
def backward_kernel(
    z_ptr,
    w_ptr,
    gw_ptr,
    greg_ptr,
    pres_ptr,
    gamma_ptr,
    dz_ptr,
    dg_ptr,
    R,
    H,
    N,
    sqrt_d,
    HAS_PRES: tl.constexpr,
    HAS_GREG: tl.constexpr,
    NEED_G: tl.constexpr,
    KIND: tl.constexpr,
    F64: tl.constexpr,
    BLOCK_R: tl.constexpr,
    BLOCK_N: tl.constexpr,
):
    pid = tl.program_id(0)
    rows, rmask, h, inb, allowed, offs = _rows(pid, R, H, N, pres_ptr, HAS_PRES, BLOCK_R, BLOCK_N)
    cdt = tl.float64 if F64 else tl.float32
    p = tl.load(w_ptr + offs, mask=inb, other=0.0).to(cdt)
    g = tl.load(gw_ptr + offs, mask=inb, other=0.0).to(cdt)
    if KIND == 0:
        dzs = p * (g - tl.sum(p * g, 1)[:, None])
    elif KIND == 1:
        supp = p > 0
        c = tl.sum(supp.to(cdt), 1)
        gbar = tl.sum(tl.where(supp, g, 0.0), 1) / tl.maximum(c, 1.0)
        gam = tl.load(gamma_ptr + h, mask=rmask, other=1.0).to(cdt)
        dzs = tl.where(supp, g - gbar[:, None], 0.0) / gam[:, None]
        if NEED_G:
            dg = -(tl.sum(g * p, 1) - gbar) / gam
            tl.store(dg_ptr + rows, dg, mask=rmask)
    else:
        r = tl.sqrt(p)
        rs = tl.maximum(tl.sum(r, 1), 1.0)
        ratio = tl.sum(r * g, 1) / rs
        dzs = r * g - r * ratio[:, None]
    dz = dzs / sqrt_d
    if HAS_GREG:
        z = tl.load(z_ptr + offs, mask=inb, other=0.0).to(cdt)
        greg = tl.load(greg_ptr + rows, mask=rmask, other=0.0).to(cdt)
        n_allowed = tl.maximum(tl.sum(allowed.to(cdt), 1), 1.0)
        dz = dz + tl.where(allowed, (2.0 * greg / n_allowed)[:, None] * z, 0.0)
    tl.store(dz_ptr + offs, dz, mask=inb)
