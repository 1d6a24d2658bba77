// Fused pair kernels of jaxdem for the CPU (XLA FFI custom calls).
//
// Each kernel is one pass over a pair list that gathers the two particles, evaluates
// the pair law and adds the force to both particles: the work XLA does in three
// passes (gather, elementwise law, scatter-add), here without the (P, 3)
// temporaries. They compute exactly what the pure-JAX reference of
// jaxdem/native/__init__.py computes (the same formulas, in the same order where it
// matters), which stays the path for autodiff and for accelerators.
//
// Physics (docstrings of jaxdem/potential.py and jaxdem/contacts.py):
//   bar strain of Eq. 3, eps = u + u^2/2, u = (r - r_e) / r_e; bar energy of Eq. 4,
//   A E' r_e (u^2/2 + u^3/6); the no-penetration barrier on s = r - r_ref + 2 delta;
//   the pair dashpot of Eq. 10 and the tangential force of Eq. 5.
#include <cmath>
#include <cstdint>
#include <cstring>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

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

// Adds a pair's force f (and its dissipative part g) to particle j at once and to
// particle i through a running sum flushed when i changes: the lists are sorted by i,
// so this halves the read-modify-writes of the scatter.
template <typename T>
struct Accumulator {
  T* F;
  T* Fd;
  int64_t cur = -1;
  T fi[3] = {0, 0, 0}, gi[3] = {0, 0, 0};
  Accumulator(T* F_, T* Fd_) : F(F_), Fd(Fd_) {}
  inline void flush() {
    if (cur >= 0)
      for (int q = 0; q < 3; ++q) F[3 * cur + q] += fi[q], Fd[3 * cur + q] += gi[q];
    for (int q = 0; q < 3; ++q) fi[q] = T(0), gi[q] = T(0);
  }
  inline void add(int64_t i, int64_t j, const T* f, const T* g) {
    if (i != cur) {
      flush();
      cur = i;
    }
    for (int q = 0; q < 3; ++q) {
      fi[q] += f[q], gi[q] += g[q];
      F[3 * j + q] -= f[q], Fd[3 * j + q] -= g[q];
    }
  }
};

// Granular contacts over the slots of a contact list (contacts.contact_pairs).
// flags: 1 dashpot, 2 Eq. 5 friction, 4 intact bonds mask their slot (exclusive).
// tables: (6, nm * nm) pair-type coefficients e, ac, alpha, lam, zt, mu.
template <ffi::DataType DT>
ffi::Error Contacts(ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                    ffi::Buffer<ffi::S32> idxb, ffi::Buffer<DT> radb, ffi::Buffer<DT> massb,
                    ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> tabb, ffi::Buffer<ffi::S32> slotb,
                    ffi::Buffer<ffi::U8> intactb, ffi::ResultBuffer<DT> Fb,
                    ffi::ResultBuffer<DT> Fdb, ffi::ResultBuffer<DT> eb, int64_t flags) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t cap = idxb.element_count() / 2;
  const int64_t nt = tabb.element_count() / 6;
  const int nm = static_cast<int>(std::lround(std::sqrt(double(nt))));
  const bool damping = flags & 1, friction = flags & 2, exclusive = flags & 4;
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data(),
          *__restrict v = vb.typed_data();
  const int32_t *__restrict I = idxb.typed_data(), *__restrict J = I + cap;
  const T *__restrict R = radb.typed_data(), *__restrict M = massb.typed_data(),
          *__restrict tab = tabb.typed_data();
  const int32_t* __restrict mat = matb.typed_data();
  const int32_t* __restrict slot = slotb.typed_data();
  const uint8_t* __restrict intact = intactb.typed_data();
  T* F = Fb->typed_data();
  T* Fd = Fdb->typed_data();
  std::memset(F, 0, sizeof(T) * 3 * n);
  std::memset(Fd, 0, sizeof(T) * 3 * n);
  Accumulator<T> acc(F, Fd);
  double energy = 0.0;
  for (int64_t p = 0; p < cap; ++p) {
    const int64_t i = I[p], j = J[p];
    if (i >= n || j >= n) continue;
    T dx[3], dv[3];
    for (int k = 0; k < 3; ++k) dx[k] = (x0[3 * i + k] - x0[3 * j + k]) + (u[3 * i + k] - u[3 * j + k]);
    const T r2 = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2];
    const T rbar = T(0.5) * (R[i] + R[j]);
    const T r_e = T(2) * rbar;
    if (!(r2 > T(0)) || !(r2 < r_e * r_e)) continue;   // apart: no force, no energy
    if (exclusive && slot[p] >= 0 && intact[slot[p]]) continue;   // the bond acts instead
    const T r = std::sqrt(r2);
    if (!(r < r_e)) continue;
    for (int k = 0; k < 3; ++k) dv[k] = v[3 * i + k] - v[3 * j + k];
    const int t = mat[i] * nm + mat[j];
    const T e = tab[t], ac = tab[nt + t], alpha = tab[2 * nt + t];
    const T di = T(2) * R[i], dj = T(2) * R[j];
    const T a0 = T(M_PI) * (di + dj) * (di + dj) / T(8);
    const T sm = std::sqrt(M[i] * M[j] / (M[i] + M[j]));
    const T ae = ac * a0 * e;
    const T inv = T(1) / r;
    const T nrm[3] = {dx[0] * inv, dx[1] * inv, dx[2] * inv};
    const T uu = (r - r_e) / r_e;
    T fb, ebar;
    barrier(r, r_e, rbar, alpha, ae, fb, ebar);
    const T p_el = -(ae * (uu + T(0.5) * uu * uu) + fb);
    energy += double(ae * r_e * (T(0.5) * uu * uu + uu * uu * uu * T(1.0 / 6.0)) + ebar);
    const T sk = std::sqrt(ae / r_e);
    const T vn = dv[0] * nrm[0] + dv[1] * nrm[1] + dv[2] * nrm[2];
    T pn = p_el;
    if (damping) pn = pn - T(2) * tab[3 * nt + t] * sm * sk * vn;
    pn = pn > T(0) ? pn : T(0);
    T f[3] = {pn * nrm[0], pn * nrm[1], pn * nrm[2]};
    if (friction) {
      const T ut[3] = {dv[0] - vn * nrm[0], dv[1] - vn * nrm[1], dv[2] - vn * nrm[2]};
      const T ut2 = ut[0] * ut[0] + ut[1] * ut[1] + ut[2] * ut[2];
      if (ut2 > T(0)) {
        const T eta = T(2) * tab[4 * nt + t] * sm * sk;
        const T coulomb = tab[5 * nt + t] * pn / std::sqrt(ut2);
        const T gain = eta < coulomb ? eta : coulomb;
        for (int q = 0; q < 3; ++q) f[q] -= gain * ut[q];
      }
    }
    const T g[3] = {f[0] - p_el * nrm[0], f[1] - p_el * nrm[1], f[2] - p_el * nrm[2]};
    acc.add(i, j, f, g);
  }
  acc.flush();
  eb->typed_data()[0] = T(energy);
  return ffi::Error::Success();
}

// Bonds (contacts.bond_pairs, sharp criterion), weighted by w (1 intact, 0 broken).
// flags: 1 dashpot. inv_re = 1 / r_e and kd = c sqrt(ae / r_e) (the dashpot) are
// constants of the bond, computed once per run: a division and a square root less
// per bond and step. Returns the force and its dissipative part on every particle and
// the weighted sum of the bond energies.
template <ffi::DataType DT>
ffi::Error Bonds(ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                 ffi::Buffer<ffi::S32> ib, ffi::Buffer<ffi::S32> jb, ffi::Buffer<DT> reb,
                 ffi::Buffer<DT> rbarb, ffi::Buffer<DT> aeb, ffi::Buffer<DT> alphab,
                 ffi::Buffer<DT> cb, ffi::Buffer<DT> wb, ffi::Buffer<DT> invb,
                 ffi::Buffer<DT> kdb, ffi::ResultBuffer<DT> Fb,
                 ffi::ResultBuffer<DT> Fdb, ffi::ResultBuffer<DT> ebb, int64_t flags) {
  using T = ffi::NativeType<DT>;
  const int64_t n = x0b.element_count() / 3;
  const int64_t nb = ib.element_count();
  const bool damping = flags & 1;
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data(),
          *__restrict v = vb.typed_data();
  const int32_t *__restrict I = ib.typed_data(), *__restrict J = jb.typed_data();
  const T *__restrict re = reb.typed_data(), *__restrict rb = rbarb.typed_data(),
          *__restrict AE = aeb.typed_data();
  const T *__restrict AL = alphab.typed_data(), *__restrict C = cb.typed_data(),
          *__restrict W = wb.typed_data();
  const T *__restrict INV = invb.typed_data(), *__restrict KD = kdb.typed_data();
  (void)C;
  T* F = Fb->typed_data();
  T* Fd = Fdb->typed_data();
  std::memset(F, 0, sizeof(T) * 3 * n);
  std::memset(Fd, 0, sizeof(T) * 3 * n);
  Accumulator<T> acc(F, Fd);
  double energy = 0.0;
  for (int64_t b = 0; b < nb; ++b) {
    const T wt = W[b];
    if (wt == T(0)) continue;   // broken
    const int64_t i = I[b], j = J[b];
    T dx[3], dv[3];
    for (int k = 0; k < 3; ++k) dx[k] = (x0[3 * i + k] - x0[3 * j + k]) + (u[3 * i + k] - u[3 * j + k]);
    const T r2 = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2];
    if (!(r2 > T(0))) continue;
    const T r_e = re[b], rbar = rb[b], ae = AE[b];
    const T r = std::sqrt(r2);
    const T inv = T(1) / r;
    const T nrm[3] = {dx[0] * inv, dx[1] * inv, dx[2] * inv};
    const T r_ref = r_e < T(2) * rbar ? r_e : T(2) * rbar;
    const T uu = (r - r_e) * INV[b];
    T fb, ebar;
    barrier(r, r_ref, rbar, AL[b], ae, fb, ebar);
    energy += double(wt * (ae * r_e * (T(0.5) * uu * uu + uu * uu * uu * T(1.0 / 6.0)) + ebar));
    const T fmag = -(ae * (uu + T(0.5) * uu * uu) + fb);
    T fd = T(0);
    if (damping) {
      for (int k = 0; k < 3; ++k) dv[k] = v[3 * i + k] - v[3 * j + k];
      const T vn = dv[0] * nrm[0] + dv[1] * nrm[1] + dv[2] * nrm[2];
      fd = -KD[b] * vn;
    }
    const T ft = (fmag + fd) * wt, fdw = fd * wt;
    const T f[3] = {ft * nrm[0], ft * nrm[1], ft * nrm[2]};
    const T g[3] = {fdw * nrm[0], fdw * nrm[1], fdw * nrm[2]};
    acc.add(i, j, f, g);
  }
  acc.flush();
  ebb->typed_data()[0] = T(energy);
  return ffi::Error::Success();
}

// Rigid boundaries (boundaries.wall_forces with Model._wall's coefficients), all of
// them in one pass. mp: (5, nm) per material e_prime, contact_area_factor, alpha,
// damping_ratio, viscosity_ratio. wp: (B, 16) per boundary origin (3), shift (3),
// shape (3: the unit normal of a plane, the half size of a box), velocity (3), young,
// damping, viscosity (negative: the material's), friction. wf: (B) flags 1 dashpot,
// 2 Eq. 5 friction, 4 box. Returns the force and its dissipative part on every
// particle, each boundary's reaction, and (elastic energy, sum f . V_b, sum f_d . V_b).
template <ffi::DataType DT>
ffi::Error Walls(ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb, ffi::Buffer<DT> radb,
                 ffi::Buffer<DT> massb, ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> mpb,
                 ffi::Buffer<DT> wpb, ffi::Buffer<ffi::S32> wfb, ffi::ResultBuffer<DT> Fb,
                 ffi::ResultBuffer<DT> Fdb, ffi::ResultBuffer<DT> reb, ffi::ResultBuffer<DT> scb) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t nm = mpb.element_count() / 5;
  const int64_t nw = wfb.element_count();
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data(),
          *__restrict v = vb.typed_data();
  const T *__restrict R = radb.typed_data(), *__restrict M = massb.typed_data();
  const int32_t* __restrict mat = matb.typed_data();
  const T *__restrict mp = mpb.typed_data(), *__restrict wp = wpb.typed_data();
  const int32_t* __restrict wf = wfb.typed_data();
  T* F = Fb->typed_data();
  T* Fd = Fdb->typed_data();
  T* react = reb->typed_data();
  std::memset(F, 0, sizeof(T) * 3 * n);
  std::memset(Fd, 0, sizeof(T) * 3 * n);
  double energy = 0.0, p_bound = 0.0, p_diss = 0.0;
  for (int64_t b = 0; b < nw; ++b) {
    const T* w = wp + 16 * b;
    const bool damping = wf[b] & 1, friction = wf[b] & 2, box = wf[b] & 4;
    double rx = 0.0, ry = 0.0, rz = 0.0;
    for (int64_t i = 0; i < n; ++i) {
      T rel[3], nrm[3], h;
      for (int k = 0; k < 3; ++k) rel[k] = (x0[3 * i + k] - w[k]) + (u[3 * i + k] - w[3 + k]);
      if (!box) {
        h = rel[0] * w[6] + rel[1] * w[7] + rel[2] * w[8];
        if (!(h < R[i])) continue;
        nrm[0] = w[6], nrm[1] = w[7], nrm[2] = w[8];
      } else {   // boundaries.box_distance
        T q[3], out[3], sg[3];
        bool is_out = false;
        int kmax = 0;
        for (int k = 0; k < 3; ++k) {
          q[k] = std::fabs(rel[k]) - w[6 + k];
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
        if (!(h < R[i])) continue;
      }
      const int m = mat[i];
      const T ep = mp[m], ac = mp[nm + m], alpha = mp[2 * nm + m];
      const T lam = w[13] < T(0) ? mp[3 * nm + m] : w[13];
      const T zt = w[14] < T(0) ? mp[4 * nm + m] : w[14];
      const T e = T(2) * ep * w[12] / (ep + w[12]);   // potential.series_modulus
      const T Ri = R[i];
      const T a0 = T(M_PI) * (T(4) * Ri) * (T(4) * Ri) / T(8);
      const T ae = ac * a0 * e;
      const T sm = std::sqrt(M[i]);
      const T r = T(2) * h, r_e = T(2) * Ri;   // the mirror image: Phi_c(2h) / 2
      const T uu = (r - r_e) / r_e;
      T fb, ebar;
      barrier(r, r_e, Ri, alpha, ae, fb, ebar);
      const T p_el = -(ae * (uu + T(0.5) * uu * uu) + fb);
      energy += double(T(0.5) * (ae * r_e * (T(0.5) * uu * uu + uu * uu * uu * T(1.0 / 6.0)) + ebar));
      const T sk = std::sqrt(ae / Ri);
      T dv[3];
      for (int k = 0; k < 3; ++k) dv[k] = v[3 * i + k] - w[9 + k];
      const T vn = dv[0] * nrm[0] + dv[1] * nrm[1] + dv[2] * nrm[2];
      T pn = p_el;
      if (damping) pn = pn - T(2) * lam * sm * sk * vn;
      pn = pn > T(0) ? pn : T(0);
      T f[3] = {pn * nrm[0], pn * nrm[1], pn * nrm[2]};
      if (friction) {
        const T ut[3] = {dv[0] - vn * nrm[0], dv[1] - vn * nrm[1], dv[2] - vn * nrm[2]};
        const T ut2 = ut[0] * ut[0] + ut[1] * ut[1] + ut[2] * ut[2];
        if (ut2 > T(0)) {
          const T eta = T(2) * zt * sm * sk;
          const T coulomb = w[15] * pn / std::sqrt(ut2);
          const T gain = eta < coulomb ? eta : coulomb;
          for (int k = 0; k < 3; ++k) f[k] -= gain * ut[k];
        }
      }
      for (int k = 0; k < 3; ++k) {
        const T g = f[k] - p_el * nrm[k];
        F[3 * i + k] += f[k];
        Fd[3 * i + k] += g;
        p_bound += double(f[k] * w[9 + k]);
        p_diss += double(g * w[9 + k]);
      }
      rx -= double(f[0]), ry -= double(f[1]), rz -= double(f[2]);
    }
    react[3 * b] = T(rx), react[3 * b + 1] = T(ry), react[3 * b + 2] = T(rz);
  }
  T* sc = scb->typed_data();
  sc[0] = T(energy), sc[1] = T(p_bound), sc[2] = T(p_diss);
  return ffi::Error::Success();
}

// Bond lengths |x_i - x_j| (the fracture test's input, bonds.break_bonds).
template <ffi::DataType DT>
ffi::Error BondLength(ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<ffi::S32> ib,
                      ffi::Buffer<ffi::S32> jb, ffi::ResultBuffer<DT> rb) {
  using T = ffi::NativeType<DT>;
  const int64_t nb = ib.element_count();
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data();
  const int32_t *__restrict I = ib.typed_data(), *__restrict J = jb.typed_data();
  T* __restrict out = rb->typed_data();
  for (int64_t b = 0; b < nb; ++b) {
    const int64_t i = I[b], j = J[b];
    T d[3];
    for (int k = 0; k < 3; ++k) d[k] = (x0[3 * i + k] - x0[3 * j + k]) + (u[3 * i + k] - u[3 * j + k]);
    out[b] = std::sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  }
  return ffi::Error::Success();
}

}  // namespace

#define JAXDEM_CONTACTS(NAME, DT)                                                   \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Contacts<DT>,                                 \
                                ffi::Ffi::Bind()                                    \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<ffi::U8>>()                    \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Attr<int64_t>("flags"));

#define JAXDEM_BONDS(NAME, DT)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Bonds<DT>,                                    \
                                ffi::Ffi::Bind()                                    \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Attr<int64_t>("flags"));

#define JAXDEM_LENGTH(NAME, DT)                                                     \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, BondLength<DT>,                               \
                                ffi::Ffi::Bind()                                    \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Ret<ffi::Buffer<DT>>());

#define JAXDEM_WALLS(NAME, DT)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Walls<DT>,                                    \
                                ffi::Ffi::Bind()                                    \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<DT>>()                         \
                                    .Arg<ffi::Buffer<ffi::S32>>()                   \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>()                         \
                                    .Ret<ffi::Buffer<DT>>());

JAXDEM_CONTACTS(JaxdemContactsF32, ffi::F32)
JAXDEM_CONTACTS(JaxdemContactsF64, ffi::F64)
JAXDEM_BONDS(JaxdemBondsF32, ffi::F32)
JAXDEM_BONDS(JaxdemBondsF64, ffi::F64)
JAXDEM_LENGTH(JaxdemBondLengthF32, ffi::F32)
JAXDEM_LENGTH(JaxdemBondLengthF64, ffi::F64)
JAXDEM_WALLS(JaxdemWallsF32, ffi::F32)
JAXDEM_WALLS(JaxdemWallsF64, ffi::F64)
