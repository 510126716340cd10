"""Independent implementations for the tests, written from the paper and docs/design.md, not from the package."""
import numpy as np

M0, LF, LR, JZ, CF, CR, TS = 1729.0, 1.49, 1.16, 2483.0, 1.42e5, 2.93e5, 0.02


def paper_matrices(mu, dm, vx=20.0):
    """A, B exactly as printed in the paper (eq. matrices_system), Cf, Cr scaled by mu, mass + dm."""
    cf, cr, m = mu * CF, mu * CR, M0 + dm
    a = TS * np.array([[1 / TS - (cf + cr) / (m * vx), (-LF * cf + LR * cr - m * vx ** 2) / (m * vx ** 2)],
                       [(-LF * cf + LR * cr) / JZ, 1 / TS - (LF ** 2 * cf + LR ** 2 * cr) / (JZ * vx)]])
    b = TS * np.array([cf / (m * vx), cf * LF / JZ])
    return a, b


def control_plant(mu, dm, vx=20.0):
    import control
    a, b = paper_matrices(mu, dm, vx)
    return control.ss(a, b.reshape(2, 1), [[0.0, 1.0]], [[0.0]], TS)


def control_pi(kp, ti):
    """Tustin PI kp(1 + Ts/(2Ti)(z+1)/(z-1)) as a python-control transfer function."""
    import control
    al = TS / (2 * ti)
    return control.tf([kp * (1 + al), kp * (al - 1)], [1.0, -1.0], TS)


def rule_via_control(mu, dm, vx=20.0, fc=3.5, pm=80.0):
    """docs/design.md §4 from python-control's frequency response of the paper's model."""
    import control
    wc = 2 * np.pi * fc
    p = complex(control.frequency_response(control_plant(mu, dm, vx), [wc]).complex.ravel()[0])
    phi_c = np.deg2rad(-180 + pm) - np.angle(p)
    wp = 2 / TS * np.tan(wc * TS / 2)
    return np.cos(phi_c) / abs(p), 1 / (wp * np.tan(-phi_c)), np.rad2deg(phi_c)


def lfsr9(n, state=0x1FF):
    """Galois-free textbook Fibonacci LFSR, 9 bits, taps 9 and 5, shifting right, output bit 0."""
    out = []
    for _ in range(n):
        out.append(state & 1)
        bit = ((state >> 0) ^ (state >> 4)) & 1
        state = (state >> 1) | (bit << 8)
    return np.array(out, dtype=np.int8)


PAPER_CAR = (M0, LF, LR, JZ, CF, CR)


def car_continuous(mu, dm, vx=20.0, tau=0.0, car=PAPER_CAR):
    """The continuous single-track car from the textbook equations, with a first-order actuator if tau > 0:
    state [beta, r] (tau = 0) or [beta, r, delta]; input the steer command; output r. `car`: (m0, lf, lr, Jz,
    Cf, Cr) of another car."""
    M0, LF, LR, JZ, CF, CR = car
    cf, cr, m = mu * CF, mu * CR, M0 + dm
    a = np.array([[-(cf + cr) / (m * vx), (LR * cr - LF * cf) / (m * vx ** 2) - 1.0],
                  [(LR * cr - LF * cf) / JZ, -(LF ** 2 * cf + LR ** 2 * cr) / (JZ * vx)]])
    b = np.array([cf / (m * vx), cf * LF / JZ])
    if tau == 0:
        return a, b.reshape(2, 1), np.array([[0.0, 1.0]])
    a3 = np.zeros((3, 3))
    a3[:2, :2], a3[:2, 2], a3[2, 2] = a, b, -1.0 / tau
    return a3, np.array([[0.0], [0.0], [1.0 / tau]]), np.array([[0.0, 1.0, 0.0]])


def control_car(mu, dm, vx=20.0, tau=0.0, d=0, car=PAPER_CAR):
    """The car sampled with a zero-order hold by python-control, times z^-d."""
    import control
    a, b, c = car_continuous(mu, dm, vx, tau, car)
    sys_ = control.c2d(control.ss(a, b, c, [[0.0]]), TS, method="zoh")
    if d:
        sys_ = control.tf(sys_) * control.tf([1.0], [1.0] + [0.0] * d, TS)
    return sys_


def car_rule_via_control(mu, dm, vx=20.0, tau=0.0, d=0, fc=3.5, pm=80.0, fmin=0.5, lag_deg=5.0, car=PAPER_CAR):
    """The family's rule from python-control's frequency response: the closed form at fc if the controller
    phase is <= -lag_deg there, else the largest crossover in [fmin, fc] where it is (brentq on a grid)."""
    import control
    from scipy.optimize import brentq
    sys_ = control_car(mu, dm, vx, tau, d, car)

    wc = 2 * np.pi * fc
    grid = np.linspace(1e-4, wc, 4000)              # the phase unwrapped from w -> 0 on a dense grid
    unwrapped = np.unwrap(np.angle(control.frequency_response(sys_, grid).complex.ravel()))

    def phase(w):                                   # the branch of angle(P(w)) nearest the unwrapped curve
        p = np.angle(complex(control.frequency_response(sys_, [w]).complex.ravel()[0]))
        return p + 2 * np.pi * np.round((np.interp(w, grid, unwrapped) - p) / (2 * np.pi))

    def phi_c(w):
        return np.deg2rad(-180 + pm) - phase(w)

    w = wc
    if phi_c(wc) > -np.deg2rad(lag_deg):
        ws = np.linspace(2 * np.pi * fmin, wc, 200)
        vals = np.array([phi_c(x) + np.deg2rad(lag_deg) for x in ws])
        ok = np.flatnonzero(vals <= 0)
        if ok.size == 0:
            return None
        j = ok[-1]
        w = brentq(lambda x: phi_c(x) + np.deg2rad(lag_deg), ws[j], ws[j + 1], xtol=1e-14, rtol=1e-13)
    p = complex(control.frequency_response(sys_, [w]).complex.ravel()[0])
    ph = phi_c(w)
    wp = 2 / TS * np.tan(w * TS / 2)
    return np.cos(ph) / abs(p), 1 / (wp * np.tan(-ph)), w / (2 * np.pi)
