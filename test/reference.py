"""Independent implementations for the tests, written from the paper and DESIGN.md, not from the package."""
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
    """DESIGN §4 from python-control's frequency response of the paper's model."""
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
