// The laws the fused kernels share (kernels.cc, extras.cc): the contact law of a
// touching pair or of a particle at a boundary, and the boundaries' geometry. Each is
// the C++ of the Python function it names, written once for every kernel.
#pragma once

#include <cmath>

namespace jaxdem_law {

constexpr double kBarrierLinear = 1e-2;  // potential.BARRIER_LINEAR_FRACTION

// Barrier force dPhi_b/dr and energy Phi_b (potential.barrier_force/barrier_energy);
// zero for s >= s_b, the usual case.
template <typename T>
inline void barrier(T r, T r_ref, T rbar, T alpha, T ae, T& force, T& energy) {
  const T delta = alpha * rbar;
  const T s = r - r_ref + T(2) * delta;
  const T s_b = delta;
  if (!(s < s_b)) {
    force = T(0), energy = T(0);
    return;
  }
  const T k_b = T(0.5) * s_b * ae / (T(2) * rbar);
  const T s_m = T(kBarrierLinear) * s_b;
  const T s_c = s > s_m ? s : s_m;
  force = -k_b * (s_b * s_b - s_c * s_c) / (s_c * s_c);
  const T phi_c = k_b * (s_b - s_c) * (s_b - s_c) / s_c;
  energy = s < s_m ? phi_c - k_b * (s_b * s_b - s_m * s_m) / (s_m * s_m) * (s - s_m) : phi_c;
}

// The contact law of a touching pair (contacts.contact_pairs / boundaries.wall_forces
// after the geometry): compression of the bar of Eq. 3 with r_e = 2 rbar plus the
// barrier, the dashpot of Eq. 10 and Eq. 5 on the stiffness k (A E' / 2 rbar for a
// pair, A E' / R for a boundary). c_sm and eta_sm are 2 lambda_d sqrt(m) and
// 2 zeta_t sqrt(m). Writes the force f and its dissipative part g; returns the energy.
template <typename T>
inline T contact_law(T r, T rbar, T alpha, T ae, T k, T c_sm, T eta_sm, T mu, const T* nrm,
                     const T* dv, bool damping, bool friction, T* f, T* g) {
  const T r_e = T(2) * rbar;
  const T uu = (r - r_e) / r_e;
  T fb, ebar;
  barrier(r, r_e, rbar, alpha, ae, fb, ebar);
  const T p_el = -(ae * (uu + T(0.5) * uu * uu) + fb);
  const T sk = std::sqrt(k);
  const T vn = dv[0] * nrm[0] + dv[1] * nrm[1] + dv[2] * nrm[2];
  T pn = p_el;
  if (damping) pn = pn - c_sm * sk * vn;
  pn = pn > T(0) ? pn : T(0);
  for (int k = 0; k < 3; ++k) f[k] = pn * nrm[k];
  if (friction) {
    const T ut[3] = {dv[0] - vn * nrm[0], dv[1] - vn * nrm[1], dv[2] - vn * nrm[2]};
    const T ut2 = ut[0] * ut[0] + ut[1] * ut[1] + ut[2] * ut[2];
    if (ut2 > T(0)) {
      const T eta = eta_sm * sk;
      const T coulomb = mu * pn / std::sqrt(ut2);
      const T gain = eta < coulomb ? eta : coulomb;
      for (int k = 0; k < 3; ++k) f[k] -= gain * ut[k];
    }
  }
  for (int k = 0; k < 3; ++k) g[k] = f[k] - p_el * nrm[k];
  return ae * r_e * (T(0.5) * uu * uu + uu * uu * uu * T(1.0 / 6.0)) + ebar;
}

// boundaries.box_distance: the signed distance h of a centre at rel (relative to the
// box's centre) from the surface of the box of half size half (negative inside), and
// the outward unit normal nrm at the closest surface point.
template <typename T>
inline T box_gap(const T* rel, const T* half, T* nrm) {
  T q[3], out[3], sg[3], h;
  bool is_out = false;
  int kmax = 0;
  for (int k = 0; k < 3; ++k) {
    q[k] = std::fabs(rel[k]) - half[k];
    out[k] = q[k] > T(0) ? q[k] : T(0);
    sg[k] = rel[k] > T(0) ? T(1) : (rel[k] < T(0) ? T(-1) : T(0));
    is_out = is_out || q[k] > T(0);
    if (q[k] > q[kmax]) kmax = k;
  }
  if (is_out) {
    const T o2 = out[0] * out[0] + out[1] * out[1] + out[2] * out[2];
    h = o2 > T(0) ? std::sqrt(o2) : T(0);
    const T inv = o2 > T(0) ? T(1) / h : T(1);
    for (int k = 0; k < 3; ++k) nrm[k] = sg[k] * out[k] * inv;
  } else {
    h = q[kmax];
    for (int k = 0; k < 3; ++k) nrm[k] = k == kmax ? sg[k] : T(0);
  }
  return h;
}

// boundaries.plane_distance: the signed distance of the centre x0 + u from a plane;
// w is the boundary's row of the walls kernels (origin, shift, unit normal, ...), the
// centre taken relative to the boundary as (x0 - origin) + (u - shift).
template <typename T>
inline T plane_gap(const T* x0, const T* u, const T* w) {
  return ((x0[0] - w[0]) + (u[0] - w[3])) * w[6] + ((x0[1] - w[1]) + (u[1] - w[4])) * w[7] +
         ((x0[2] - w[2]) + (u[2] - w[5])) * w[8];
}

// The coefficients of a particle of material m at a boundary (boundaries.wall_forces):
// the penetration fraction alpha, A E' with the series modulus of the particle's E'
// and the boundary's (w[12]) on the reference area pi (4R)^2 / 8, the normal and
// tangential damping ratios (the boundary's w[13], w[14], or the material's where
// negative) and sqrt(m). mp: the material table, nm materials per column.
template <typename T>
struct WallCoefficients {
  T alpha, ae, lam, zt, sm;
};

template <typename T, typename I>
inline WallCoefficients<T> wall_coefficients(const T* mp, I nm, int m, const T* w, T Ri, T Mi) {
  const T ep = mp[m], ac = mp[nm + m];
  const T e = T(2) * ep * w[12] / (ep + w[12]);   // potential.series_modulus
  const T a0 = T(M_PI) * (T(4) * Ri) * (T(4) * Ri) / T(8);
  return {mp[2 * nm + m], ac * a0 * e, w[13] < T(0) ? mp[3 * nm + m] : w[13],
          w[14] < T(0) ? mp[4 * nm + m] : w[14], std::sqrt(Mi)};
}

}  // namespace jaxdem_law
