"""The simulator's inner loop as float-only kernels: physics step, body-rate PID + allocation, attitude loop.

ONE implementation, three ways to run it: plain Python (the default; state in Python lists, which index
fast from the interpreter), compiled with numba's JIT (`FORMATION_SIM_KERNEL=numba`, or the older
`FORMATION_SIM_NUMBA=1`, with numba installed; state in float64 arrays), or compiled ahead of time into an
extension module that needs numpy but not numba at run time (`sim.kernel_aot`: `formation-sim --build-kernel`
once, then `FORMATION_SIM_KERNEL=aot`; float64 arrays too). `sim.physics.QuadPlant`,
`sim.rate_control.RateController` and `sim.attitude_control.AttitudeController` are thin wrappers that keep
their state vectors here, and `SimAutopilot.advance` runs all physics steps between two outer-loop ticks in one
`inner` call.

Why the JIT is opt-in: numba costs ~100 MB of RSS per process and ~1-2 s of import + cache load (a first compile
takes 10-20 s and is cached under __pycache__); worth it where many vehicles share one process (`bench.inproc`
turns it on when numba is importable unless FORMATION_SIM_NUMBA=0), not for one real-time `formation-sim` per
vehicle (see docs/PERFORMANCE.md). The ahead-of-time module has its speed without its memory, and runs by default
once built (`FORMATION_SIM_KERNEL=auto`, in the sims and in `formation launch --inproc`).

State vector of a plant (`xp`) and of a rate controller (`xr`), parameters (`pp`, `pr`, `pa`): index
constants below. Written in a numba-compatible subset: floats, ints,
tuples, math, indexing; no Python objects.
"""

from __future__ import annotations

import math
import os

GRAVITY_M_S2 = 9.80665
_K = 0.7071067811865476

# ---- plant state xp
PN, PE, PD, VN, VE, VD, QW, QX, QY, QZ, WX, WY, WZ, W1, W2, W3, W4, ACC_N, ACC_E, ACC_D, ON_GROUND, THRUST = range(22)
NXP = 22
# ---- plant parameters pp
(P_MASS, P_IX, P_IY, P_IZ, P_KT, P_KQ, P_ARM, P_WMAX, P_CURVE_ON, P_CURVE_F, P_WIND_N, P_WIND_E, P_WIND_D,
 P_FEXT_N, P_FEXT_E, P_FEXT_D, P_GROUND, P_DRAG_XY, P_DRAG_Z, P_KD, P_TAU, P_GE_ON, P_RADIUS, P_ROTOR_H) = range(24)
NPP = 24
# ---- rate controller state xr
R_GX, R_GY, R_GZ, R_DX, R_DY, R_DZ, R_IX, R_IY, R_IZ, R_SX, R_SY, R_SZ, R_SATURATED = range(13)
NXR = 13
# ---- rate controller parameters pr
(G_DT, G_AGYRO, G_AD, G_PX, G_PY, G_PZ, G_IX, G_IY, G_IZ, G_DX, G_DY, G_DZ, G_LX, G_LY, G_LZ) = range(15)
NPR = 15
# ---- attitude parameters pa
A_KX, A_KY, A_KZ, A_YAWW, A_RMX, A_RMY, A_RMZ = range(7)
NPA = 7

I_FACTOR_SCALE = math.radians(400.0)


def numba_wanted(default: bool = False, env: dict[str, str] | None = None) -> bool:
    """FORMATION_SIM_NUMBA, the older switch for numba's JIT (FORMATION_SIM_KERNEL=numba is the newer), read where a
    kernel is chosen (sim.kernel_aot.check, bench.inproc): importing this module compiles nothing."""
    v = (os.environ if env is None else env).get("FORMATION_SIM_NUMBA")
    return default if v in (None, "") else v not in ("0", "false", "no")


def _maybe_jit(fn):
    return fn


# ================================================================================================ plant


def plant_step(xp, pp, c1, c2, c3, c4, dt):
    """One physics step (see sim.physics for the model)."""
    a = 1.0 - math.exp(-dt / pp[P_TAU])
    w_max = pp[P_WMAX]
    if pp[P_CURVE_ON] != 0.0:
        f = pp[P_CURVE_F]
        g = 1.0 - f
        s1, s2, s3, s4 = f * c1 * c1 + g * c1, f * c2 * c2 + g * c2, f * c3 * c3 + g * c3, f * c4 * c4 + g * c4
    else:
        s1, s2, s3, s4 = c1, c2, c3, c4
    w1 = xp[W1] + a * (w_max * math.sqrt(s1) - xp[W1])
    w2 = xp[W2] + a * (w_max * math.sqrt(s2) - xp[W2])
    w3 = xp[W3] + a * (w_max * math.sqrt(s3) - xp[W3])
    w4 = xp[W4] + a * (w_max * math.sqrt(s4) - xp[W4])
    xp[W1] = w1
    xp[W2] = w2
    xp[W3] = w3
    xp[W4] = w4
    w1, w2, w3, w4 = w1 * w1, w2 * w2, w3 * w3, w4 * w4

    qw, qx, qy, qz = xp[QW], xp[QX], xp[QY], xp[QZ]
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)

    kt = pp[P_KT]
    t1, t2, t3, t4 = kt * w1, kt * w2, kt * w3, kt * w4
    if pp[P_GE_ON] != 0.0:
        # Cheeseman-Bennett per rotor at its own hub height above the ground, clamped at 0.5 R.
        radius = pp[P_RADIUS]
        arm = pp[P_ARM]
        base = pp[P_GROUND] - xp[PD] + r22 * pp[P_ROTOR_H]
        z = max(base - arm * (r20 * 1.0 + r21 * 1.0), 0.5 * radius)
        k = radius / (4.0 * z)
        t1 = t1 / (1.0 - k * k)
        z = max(base - arm * (r20 * -1.0 + r21 * -1.0), 0.5 * radius)
        k = radius / (4.0 * z)
        t2 = t2 / (1.0 - k * k)
        z = max(base - arm * (r20 * 1.0 + r21 * -1.0), 0.5 * radius)
        k = radius / (4.0 * z)
        t3 = t3 / (1.0 - k * k)
        z = max(base - arm * (r20 * -1.0 + r21 * 1.0), 0.5 * radius)
        k = radius / (4.0 * z)
        t4 = t4 / (1.0 - k * k)
    thrust = t1 + t2 + t3 + t4
    xp[THRUST] = thrust

    van, vae, vad = xp[VN] - pp[P_WIND_N], xp[VE] - pp[P_WIND_E], xp[VD] - pp[P_WIND_D]
    bx = r00 * van + r10 * vae + r20 * vad
    by = r01 * van + r11 * vae + r21 * vad
    bz = r02 * van + r12 * vae + r22 * vad
    fx = -pp[P_DRAG_XY] * bx
    fy = -pp[P_DRAG_XY] * by
    fz = -pp[P_DRAG_Z] * bz - thrust
    inv_m = 1.0 / pp[P_MASS]
    an = (r00 * fx + r01 * fy + r02 * fz + pp[P_FEXT_N]) * inv_m
    ae = (r10 * fx + r11 * fy + r12 * fz + pp[P_FEXT_E]) * inv_m
    ad = (r20 * fx + r21 * fy + r22 * fz + pp[P_FEXT_D]) * inv_m + GRAVITY_M_S2

    arm = pp[P_ARM]
    wx, wy, wz = xp[WX], xp[WY], xp[WZ]
    kd = pp[P_KD]
    ix, iy, iz = pp[P_IX], pp[P_IY], pp[P_IZ]
    tx = arm * (-t1 + t2 + t3 - t4) - kd * wx
    ty = arm * (t1 - t2 + t3 - t4) - kd * wy
    tz = pp[P_KQ] * (w1 + w2 - w3 - w4) - kd * wz
    wx += dt * (tx - (iz - iy) * wy * wz) / ix
    wy += dt * (ty - (ix - iz) * wz * wx) / iy
    wz += dt * (tz - (iy - ix) * wx * wy) / iz

    vn = xp[VN] + an * dt
    ve = xp[VE] + ae * dt
    vd = xp[VD] + ad * dt
    pn = xp[PN] + vn * dt
    pe = xp[PE] + ve * dt
    pd = xp[PD] + vd * dt
    h = 0.5 * dt
    nw = qw + h * (-qx * wx - qy * wy - qz * wz)
    nx = qx + h * (qw * wx + qy * wz - qz * wy)
    ny = qy + h * (qw * wy - qx * wz + qz * wx)
    nz = qz + h * (qw * wz + qx * wy - qy * wx)
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    qw, qx, qy, qz = nw * inv, nx * inv, ny * inv, nz * inv

    if pd >= pp[P_GROUND]:
        # Contact: the ground pushes back, friction stops sliding and keeps the vehicle level.
        pd = pp[P_GROUND]
        vn = ve = vd = 0.0
        an = ae = ad = 0.0
        wx = wy = wz = 0.0
        if qx != 0.0 or qy != 0.0:
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            qw, qx, qy, qz = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
        xp[ON_GROUND] = 1.0
    else:
        xp[ON_GROUND] = 0.0
    xp[PN] = pn
    xp[PE] = pe
    xp[PD] = pd
    xp[VN] = vn
    xp[VE] = ve
    xp[VD] = vd
    xp[ACC_N] = an
    xp[ACC_E] = ae
    xp[ACC_D] = ad
    xp[QW] = qw
    xp[QX] = qx
    xp[QY] = qy
    xp[QZ] = qz
    xp[WX] = wx
    xp[WY] = wy
    xp[WZ] = wz


# ================================================================================================ allocation


def desat_gain(v1, v2, v3, v4, o1, o2, o3, o4, lo, hi):
    k_min = 0.0
    k_max = 0.0
    for v, o in ((v1, o1), (v2, o2), (v3, o3), (v4, o4)):
        if abs(v) < 1e-6:
            continue
        if o < lo:
            k = (lo - o) / v
            k_min = min(k_min, k)
            k_max = max(k_max, k)
        if o > hi:
            k = (hi - o) / v
            k_min = min(k_min, k)
            k_max = max(k_max, k)
    return k_min + k_max


def minimize_saturation(v1, v2, v3, v4, o1, o2, o3, o4, lo, hi, reduce_only):
    k1 = desat_gain(v1, v2, v3, v4, o1, o2, o3, o4, lo, hi)
    if reduce_only and k1 > 0.0:
        return o1, o2, o3, o4
    o1, o2, o3, o4 = o1 + k1 * v1, o2 + k1 * v2, o3 + k1 * v3, o4 + k1 * v4
    # A second, halved pass centres the remaining saturation between both limits.
    k2 = 0.5 * desat_gain(v1, v2, v3, v4, o1, o2, o3, o4, lo, hi)
    return o1 + k2 * v1, o2 + k2 * v2, o3 + k2 * v3, o4 + k2 * v4


def allocate_desaturated(thrust, roll, pitch, yaw):
    """PX4 mix_airmode_disabled (see sim.rate_control). Motor rows: ROLL (-K, K, K, -K), PITCH (K, -K, K, -K),
    YAW (1, 1, -1, -1)."""
    o1 = thrust + roll * -_K + pitch * _K
    o2 = thrust + roll * _K + pitch * -_K
    o3 = thrust + roll * _K + pitch * _K
    o4 = thrust + roll * -_K + pitch * -_K
    o1, o2, o3, o4 = minimize_saturation(1.0, 1.0, 1.0, 1.0, o1, o2, o3, o4, 0.0, 1.0, True)
    o1, o2, o3, o4 = minimize_saturation(-_K, _K, _K, -_K, o1, o2, o3, o4, 0.0, 1.0, False)
    o1, o2, o3, o4 = minimize_saturation(_K, -_K, _K, -_K, o1, o2, o3, o4, 0.0, 1.0, False)
    o1, o2, o3, o4 = o1 + yaw * 1.0, o2 + yaw * 1.0, o3 + yaw * -1.0, o4 + yaw * -1.0
    o1, o2, o3, o4 = minimize_saturation(1.0, 1.0, -1.0, -1.0, o1, o2, o3, o4, 0.0, 1.15, False)
    o1, o2, o3, o4 = minimize_saturation(1.0, 1.0, 1.0, 1.0, o1, o2, o3, o4, 0.0, 1.0, True)
    return (min(1.0, max(0.0, o1)), min(1.0, max(0.0, o2)), min(1.0, max(0.0, o3)), min(1.0, max(0.0, o4)))


# ================================================================================================ rate loop


def _integrate_axis(cur, e, sat, gain_i, lim, dt):
    if (sat > 0.0 and e > 0.0) or (sat < 0.0 and e < 0.0):
        return cur
    # PX4: integrate less when the error is large (avoids windup during flips), 400 deg/s scale.
    f = e / I_FACTOR_SCALE
    f = max(0.0, 1.0 - f * f)
    v = cur + f * gain_i * e * dt
    return v if abs(v) <= lim else cur


def _sat_sign(u, r):
    if abs(u - r) < 1e-6:
        return 0.0
    return 1.0 if u > r else -1.0


def rate_update(xr, pr, thrust, rsp_x, rsp_y, rsp_z, wx, wy, wz, landed):
    """Rate PID + allocation: the four motor commands of one physics step (see sim.rate_control)."""
    dt = pr[G_DT]
    a = pr[G_AGYRO]
    gx0, gy0, gz0 = xr[R_GX], xr[R_GY], xr[R_GZ]
    gx = gx0 + a * (wx - gx0)
    gy = gy0 + a * (wy - gy0)
    gz = gz0 + a * (wz - gz0)
    ad = pr[G_AD]
    inv_dt = 1.0 / dt
    dx = xr[R_DX] + ad * ((gx - gx0) * inv_dt - xr[R_DX])
    dy = xr[R_DY] + ad * ((gy - gy0) * inv_dt - xr[R_DY])
    dz = xr[R_DZ] + ad * ((gz - gz0) * inv_dt - xr[R_DZ])
    xr[R_GX] = gx
    xr[R_GY] = gy
    xr[R_GZ] = gz
    xr[R_DX] = dx
    xr[R_DY] = dy
    xr[R_DZ] = dz
    ex, ey, ez = rsp_x - gx, rsp_y - gy, rsp_z - gz
    ux = pr[G_PX] * ex + xr[R_IX] - pr[G_DX] * dx
    uy = pr[G_PY] * ey + xr[R_IY] - pr[G_DY] * dy
    uz = pr[G_PZ] * ez + xr[R_IZ] - pr[G_DZ] * dz
    if landed:
        xr[R_IX] = 0.0
        xr[R_IY] = 0.0
        xr[R_IZ] = 0.0
    else:
        xr[R_IX] = _integrate_axis(xr[R_IX], ex, xr[R_SX], pr[G_IX], pr[G_LX], dt)
        xr[R_IY] = _integrate_axis(xr[R_IY], ey, xr[R_SY], pr[G_IY], pr[G_LY], dt)
        xr[R_IZ] = _integrate_axis(xr[R_IZ], ez, xr[R_SZ], pr[G_IZ], pr[G_LZ], dt)

    c1 = thrust - _K * ux + _K * uy + uz
    c2 = thrust + _K * ux - _K * uy + uz
    c3 = thrust + _K * ux + _K * uy - uz
    c4 = thrust - _K * ux - _K * uy - uz
    if 0.0 <= min(c1, c2, c3, c4) and max(c1, c2, c3, c4) <= 1.0:
        if xr[R_SATURATED] != 0.0:
            xr[R_SATURATED] = 0.0
            xr[R_SX] = 0.0
            xr[R_SY] = 0.0
            xr[R_SZ] = 0.0
        return c1, c2, c3, c4
    o1, o2, o3, o4 = allocate_desaturated(thrust, ux, uy, uz)
    # What was delivered, projected back on each axis (rows are orthogonal).
    rx = (o1 * -_K + o2 * _K + o3 * _K + o4 * -_K) / 2.0
    ry = (o1 * _K + o2 * -_K + o3 * _K + o4 * -_K) / 2.0
    rz = (o1 * 1.0 + o2 * 1.0 + o3 * -1.0 + o4 * -1.0) / 4.0
    xr[R_SX] = _sat_sign(ux, rx)
    xr[R_SY] = _sat_sign(uy, ry)
    xr[R_SZ] = _sat_sign(uz, rz)
    xr[R_SATURATED] = 1.0
    return o1, o2, o3, o4


# ================================================================================================ attitude


def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _qnorm(w, x, y, z):
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


def _clamp(v, lim):
    return max(-lim, min(lim, v))


def att_update(pa, qw, qx, qy, qz, dw, dx, dy, dz, yaw_rate_ff):
    """Body-rate setpoint (rad/s, FRD) turning attitude q towards qd (see sim.attitude_control)."""
    # Body z axes in NED.
    ezx, ezy, ezz = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    edx, edy, edz = 2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx), 1.0 - 2.0 * (dx * dx + dy * dy)
    # Shortest rotation e_z -> e_z_d.
    cx = ezy * edz - ezz * edy
    cy = ezz * edx - ezx * edz
    cz = ezx * edy - ezy * edx
    dot = ezx * edx + ezy * edy + ezz * edz
    if dot < -0.99999:
        if abs(ezx) < 0.9:
            rw, rx, ry, rz = _qnorm(0.0, 0.0, -ezz, ezy)
        else:
            rw, rx, ry, rz = _qnorm(0.0, -ezz, 0.0, ezx)
    else:
        rw, rx, ry, rz = _qnorm(1.0 + dot, cx, cy, cz)
    if abs(rx) > 1.0 - 1e-5 or abs(ry) > 1.0 - 1e-5:
        # Roll or pitch by 180 deg: the reduced attitude is ill-defined, take the full one.
        rw, rx, ry, rz = dw, dx, dy, dz
    else:
        rw, rx, ry, rz = _qmul(rw, rx, ry, rz, qw, qx, qy, qz)
    mw, mx, my, mz = _qmul(rw, -rx, -ry, -rz, dw, dx, dy, dz)
    if mw < 0.0:
        mw, mx, my, mz = -mw, -mx, -my, -mz
    w = max(-1.0, min(1.0, mw))
    z = max(-1.0, min(1.0, mz))
    yw = pa[A_YAWW]
    fw, fx, fy, fz = _qmul(rw, rx, ry, rz, math.cos(yw * math.acos(w)), 0.0, 0.0, math.sin(yw * math.asin(z)))
    ew, ex, ey, ez = _qmul(qw, -qx, -qy, -qz, fw, fx, fy, fz)
    if ew < 0.0:
        ew, ex, ey, ez = -ew, -ex, -ey, -ez
    r0 = _clamp(2.0 * ex * pa[A_KX], pa[A_RMX])
    r1 = _clamp(2.0 * ey * pa[A_KY], pa[A_RMY])
    r2 = _clamp(2.0 * ez * pa[A_KZ], pa[A_RMZ])
    if yaw_rate_ff:
        # Feed-forward is a world-z rate: map it into the body frame (PX4 does the same).
        bx = 2.0 * (qx * qz - qw * qy)
        by = 2.0 * (qy * qz + qw * qx)
        bz = 1.0 - 2.0 * (qx * qx + qy * qy)
        r0 = _clamp(r0 + bx * yaw_rate_ff, pa[A_RMX])
        r1 = _clamp(r1 + by * yaw_rate_ff, pa[A_RMY])
        r2 = _clamp(r2 + bz * yaw_rate_ff, pa[A_RMZ])
    return r0, r1, r2


# ================================================================================================ inner loop


def inner(xp, pp, xr, pr, pa, qw, qx, qy, qz, thrust, yaw_ff, direct, landed, r0, r1, r2, k, last, n_att, dt):
    """Physics steps k .. last - 1 with the motors on (no outer tick inside: the caller splits there).

    In: the outer loop's targets (q_sp, thrust_sp, yaw-rate feed-forward, `direct`: the body rates r0..r2 are
    the outer loop's and the attitude loop is bypassed; `landed`) and the current body-rate setpoint r0..r2,
    which the attitude loop rewrites every n_att steps. Out: (k, r0, r1, r2). Scalars in and out, not a
    vector of inputs: one call per outer tick, and filling / reading back a float64 array from the
    interpreter cost more than the call itself."""
    while k < last:
        if k % n_att == 0 and not direct:
            r0, r1, r2 = att_update(pa, xp[QW], xp[QX], xp[QY], xp[QZ], qw, qx, qy, qz, yaw_ff)
        c1, c2, c3, c4 = rate_update(xr, pr, thrust, r0, r1, r2, xp[WX], xp[WY], xp[WZ], landed)
        plant_step(xp, pp, c1, c2, c3, c4, dt)
        k += 1
    return k, r0, r1, r2


# ================================================================================================ backends

COMPILED = False
BACKEND = "python"  # "numba" (enable_numba), "aot" (sim.kernel_aot.enable): what runs the kernels


def use_compiled(functions: dict, backend: str) -> None:
    """Run the kernels named in `functions` on their compiled versions (sim.kernel_aot's module): the vectors made
    from now on are float64 arrays, as the compiled code takes them."""
    global COMPILED, BACKEND
    g = globals()
    for name, fn in functions.items():
        if name not in g or not callable(g[name]):
            raise ValueError(f"sim.kernel has no kernel {name!r}")
        g[name] = fn
    COMPILED, BACKEND = True, backend


# Every kernel, callees before their callers: numba resolves a function's globals when it compiles it, so a
# caller must find its callees compiled already (enable_numba here, sim.kernel_aot.build).
COMPILE_ORDER = ("desat_gain", "minimize_saturation", "allocate_desaturated", "_integrate_axis", "_sat_sign", "_qmul",
                 "_qnorm", "_clamp", "plant_step", "rate_update", "att_update", "inner")


def enable_numba() -> bool:
    """Compile the kernels with numba (cached on disk); False when numba is not importable."""
    global COMPILED, BACKEND
    if COMPILED:
        return BACKEND == "numba"
    try:
        import numba
    except ImportError:
        return False
    j = numba.njit(cache=True)
    g = globals()
    for name in COMPILE_ORDER:
        g[name] = j(g[name])
    COMPILED, BACKEND = True, "numba"
    return True


def new_vector(n: int):
    """A zeroed state / parameter vector of the active backend: a float64 array compiled, a list otherwise."""
    if COMPILED:
        import numpy as np

        return np.zeros(n)
    return [0.0] * n



def warm_up() -> None:
    """Run every kernel once on dummy vectors (numba: loads or compiles them now, not in the first step)."""
    from sim.attitude_control import AttitudeController
    from sim.config import Disturbance, Model
    from sim.physics import QuadPlant
    from sim.rate_control import RateController, RateGains

    p = QuadPlant(Model(), Disturbance(), 0.0, 0.0, 0.0, 0.0)
    r = RateController(RateGains(), 0.001)
    a = AttitudeController()
    inner(p.x, p.params, r.x, r.params, a.params, 1.0, 0.0, 0.0, 0.0, 0.6, 0.0, False, False, 0.0, 0.0, 0.0, 0, 10, 4,
          0.001)
    allocate_desaturated(0.95, 0.2, 0.0, 0.0)

