/* The scenario-1 closed loop as a scalar C loop, one flight at a time: the yardstick the
 * speed goals are measured against (benchmarks/c_reference.py builds and runs it).
 *
 * Written again from SPEC.md like benchmarks/numpy_baseline.py (which it follows line by
 * line): Euler plant and observer (the paper's x, y form, f5 = f6 = 0, g5 = g6 = 1), the
 * AFBC with its fuzzy basis (naive ratio), the command filter, rotor saturation, the
 * battery, the metrics' squared errors and energy. No wind. Double precision.
 *
 *   afbc_loop N_FLIGHTS N_STEPS   prints "flights steps seconds checksum"
 *   afbc_loop check N_STEPS       one nominal flight: prints its final pose and energy
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static const double M = 0.486, L = 0.25, IX = 0.0038, IY = 0.0038, IZ = 0.0076, IR = 3.357e-5,
                    B = 2.984e-5, D = 3.232e-7, G = 9.81, FMAX = 8.0, DT = 1e-3, WN = 20.0;
static const double C1[6] = {0.3, 0.4, 1.0, 3.0, 5.0, 3.0}, C2[6] = {0.6, 0.8, 2.0, 6.0, 10.0, 6.0},
                    GAM[6] = {0.9, 0.9, 0.9, 1.8, 0.9, 0.9}, SIG1 = 0.01, IOTA = 0.001,
                    ETA = 0.03, SIG2 = 0.01, K1[6] = {8, 8, 5, 8, 8, 8},
                    K2[6] = {16, 16, 10, 16, 16, 16};
static const double CA[3] = {-0.26, 0.0, 0.26}, CP[3] = {-10.0, 0.0, 10.0}, WA = 0.1, WP = 4.0;

static void accel(const double *x1, const double *x2, const double *u, double gyro, double ix,
                  double iy, double iz, double m, double *a) {
  double phi = x1[0], th = x1[1], psi = x1[2];
  a[0] = x2[1] * x2[2] * (iy - iz) / ix + x2[1] * IR / ix * gyro + L / ix * u[0];
  a[1] = x2[0] * x2[2] * (iz - ix) / iy - x2[0] * IR / iy * gyro + L / iy * u[1];
  a[2] = x2[0] * x2[1] * (ix - iy) / iz + D / (B * iz) * u[2];
  double thrust = u[3] / m;
  a[3] = -G + cos(phi) * cos(th) * thrust;
  a[4] = thrust * (cos(phi) * sin(th) * cos(psi) + sin(phi) * sin(psi));
  a[5] = thrust * (cos(phi) * sin(th) * sin(psi) - sin(phi) * cos(psi));
}

static void basis(double v1, double v2, const double *c, double s, double *phi) {
  double m1[3], m2[3], tot = 0;
  for (int a = 0; a < 3; a++) {
    m1[a] = exp(-0.5 * ((v1 - c[a]) / s) * ((v1 - c[a]) / s));
    m2[a] = exp(-0.5 * ((v2 - c[a]) / s) * ((v2 - c[a]) / s));
  }
  for (int a = 0; a < 3; a++)
    for (int b = 0; b < 3; b++) tot += (phi[3 * a + b] = m1[a] * m2[b]);
  for (int k = 0; k < 9; k++) phi[k] /= tot;
}

/* one AFBC subsystem: u and the Euler update of its weights */
static double loop(int i, double z1, double z2, double v1, double v2, double *theta, double *eps) {
  double phi[9], w = 0;
  basis(v1, v2, i < 3 ? CA : CP, i < 3 ? WA : WP, phi);
  double rob = tanh(z2 / IOTA);
  for (int k = 0; k < 9; k++) w += theta[k] * phi[k];
  double u = w + *eps * rob + C2[i] * z2;
  for (int k = 0; k < 9; k++) theta[k] += DT * (GAM[i] * z2 * phi[k] - SIG1 * theta[k]);
  *eps += DT * (ETA * z2 * rob - SIG2 * *eps);
  return u;
}

static double last_x1[6], last_energy, last_sq;

static double fly(long n_steps, double fx, double fy, double fz, double fm) {
  double ix = IX * fx, iy = IY * fy, iz = IZ * fz, m = M * fm;
  double x1[6] = {0, 0, 0, 1, 0, 0}, x2[6] = {0}, h1[6] = {0, 0, 0.179, 2, 0, 0}, h2[6] = {0};
  double theta[6][9] = {{0}}, eps[6] = {0}, r[2] = {0}, rdot[2] = {0};
  /* battery: MATLAB's extraction for the paper's 6S1P 3.6 V 1.55 Ah pack (numpy_baseline.py) */
  double q = 1.55, vn = 6 * 3.6, qn = 0.904 * 1.55, vfull = 6 * 1.164 * 3.6, vexp = 6 * 1.080 * 3.6;
  double qexp = 0.049 * 1.55, R = 6 * 0.01 * 3.6 / 1.55, ityp = 1.55 / 2.3, vcut = 6 * 3.0;
  double tau = 30.0, kappa = 0.8;
  double A = vfull - vexp, Bb = 3 / qexp, e0 = vfull + R * ityp - A;
  double K = (e0 - vn - R * ityp + A * exp(-Bb * qn)) * (q - qn) / (q * (qn + ityp));
  double it = 0, ifilt = 0, volt = e0 + A, sq = 0, energy = 0;
  for (long k = 0; k < n_steps; k++) {
    double t = k * DT, ph = M_PI * t / 30, w = M_PI / 30;
    double ref[4] = {1 - sin(ph + M_PI / 2), -2 * sin(ph + M_PI), 5 - 3 * sin(ph + M_PI / 2),
                     0.43 * sin(ph + M_PI)};
    double rate[4] = {-w * cos(ph + M_PI / 2), -2 * w * cos(ph + M_PI),
                      -3 * w * cos(ph + M_PI / 2), 0.43 * w * cos(ph + M_PI)};
    double pd[3] = {ref[2], ref[0], ref[1]}, pdd[3] = {rate[2], rate[0], rate[1]}, us[6];
    for (int j = 0; j < 3; j++) {
      int i = 3 + j;
      double z1 = pd[j] - h1[i], z2 = pdd[j] + C1[i] * z1 - h2[i];
      us[i] = loop(i, z1, z2, z1, pdd[j] - h2[i], theta[i], &eps[i]);
    }
    double u5 = us[4], u6 = us[5], psi = h1[2];
    double thd = atan((u5 * cos(psi) + u6 * sin(psi)) / G);
    double phd = atan(cos(thd) * (u5 * sin(psi) - u6 * cos(psi)) / G);
    double ad[3] = {r[0], r[1], ref[3]}, add[3] = {rdot[0], rdot[1], rate[3]};
    for (int i = 0; i < 3; i++) {
      double z1 = ad[i] - h1[i], z2 = add[i] + C1[i] * z1 - h2[i];
      us[i] = loop(i, z1, z2, h1[i], h2[i], theta[i], &eps[i]);
    }
    double rd[2] = {phd, thd};
    for (int j = 0; j < 2; j++) {
      double rn = r[j] + DT * rdot[j];
      rdot[j] += DT * (WN * WN * (rd[j] - r[j]) - 2 * WN * rdot[j]);
      r[j] = rn;
    }
    double F[4] = {(us[3] + us[2] - 2 * us[0]) / 4, (us[3] - us[2] - 2 * us[1]) / 4,
                   (us[3] + us[2] + 2 * us[0]) / 4, (us[3] - us[2] + 2 * us[1]) / 4};
    double om[4], power = 0;
    for (int j = 0; j < 4; j++) {
      F[j] = F[j] < 0 ? 0 : (F[j] > FMAX ? FMAX : F[j]);
      om[j] = sqrt(F[j] / B);
      power += D * om[j] * om[j] * om[j];
    }
    double u[4] = {F[2] - F[0], F[3] - F[1], F[0] - F[1] + F[2] - F[3], F[0] + F[1] + F[2] + F[3]};
    double gyro = om[0] - om[1] + om[2] - om[3];
    double err[4] = {x1[4] - ref[0], x1[5] - ref[1], x1[3] - ref[2], x1[2] - ref[3]};
    if (t >= 10.0 - 0.5 * DT)
      for (int j = 0; j < 4; j++) sq += err[j] * err[j];
    energy += power * DT;
    double acc[6], acch[6];
    accel(x1, x2, u, gyro, ix, iy, iz, m, acc);
    accel(h1, h2, u, gyro, IX, IY, IZ, M, acch);
    acch[4] = u5, acch[5] = u6;
    for (int i = 0; i < 6; i++) {
      double e = x1[i] - h1[i];
      x1[i] += DT * x2[i];
      x2[i] += DT * acc[i];
      h1[i] += DT * (h2[i] + K1[i] * e);
      h2[i] += DT * (acch[i] + K2[i] * e);
    }
    double cur = power / (kappa * (volt > vcut ? volt : vcut));
    it += cur * DT / 3600;
    ifilt += DT / tau * (cur - ifilt);
    double itc = it < 0 ? 0 : (it > 0.999 * q ? 0.999 * q : it), kq = K * q / (q - itc);
    volt = e0 - kq * ifilt - kq * itc + A * exp(-Bb * itc) - R * cur;
  }
  for (int i = 0; i < 6; i++) last_x1[i] = x1[i];
  last_energy = energy, last_sq = sq;
  return sq + 1e-3 * energy + x1[4];
}

int main(int argc, char **argv) {
  if (argc != 3) {
    fprintf(stderr, "usage: %s N_FLIGHTS N_STEPS\n", argv[0]);
    return 2;
  }
  long n = atol(argv[1]), steps = atol(argv[2]);
  if (argv[1][0] == 'c') {
    fly(steps, 1, 1, 1, 1);
    for (int i = 0; i < 6; i++) printf("%.12g ", last_x1[i]);
    printf("%.12g %.12g\n", last_energy, last_sq);
    return 0;
  }
  struct timespec t0, t1;
  double check = 0;
  unsigned s = 12345;
  clock_gettime(CLOCK_MONOTONIC, &t0);
  for (long f = 0; f < n; f++) {
    double fac[3];
    for (int j = 0; j < 3; j++) {
      s = s * 1103515245u + 12345u;
      fac[j] = 0.6 + 0.8 * ((s >> 8) & 0xffff) / 65535.0; /* inertia spread 0.4 */
    }
    check += fly(steps, fac[0], fac[1], fac[2], 1.0);
  }
  clock_gettime(CLOCK_MONOTONIC, &t1);
  double sec = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
  printf("%ld %ld %.6f %.9g\n", n, steps, sec, check);
  return 0;
}
