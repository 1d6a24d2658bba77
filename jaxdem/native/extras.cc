// Fused kernels of jaxdem's optional granular terms (XLA FFI custom calls): the
// contact list and the rigid boundaries with the tangential spring with history,
// grain rotations and rolling resistance (jaxdem/granular.py), in one pass each, as
// kernels.cc does the default laws. They compute what the pure-JAX terms
// terms.contacts_granular and terms.walls compute (the same formulas, in the same
// order where it matters); those stay the path of autodiff, of a frame's stress
// evaluation and of accelerators.
//
// Physics (docstrings of jaxdem/granular.py): the normal law of Eqs. 3-4 with the
// barrier and the dashpot of Eq. 10 (law.h); the slip of the contact points
//   v_c = (v_i - v_j) - (R_i w_i + R_j w_j) x n      (at a wall: v_i - V_b - R w x n),
// the spring-dashpot-slider of the tangential and the rolling displacement s (turned
// into the current tangent plane keeping its length, advanced by v dt, the force
// -k s - g v capped at the Coulomb limit, s = -F / k when it slides, forgotten when
// the contact opens), the torques -R n x F of the contact force and the rolling couple
// R_eff n x F_r.
#include <cmath>
#include <cstdint>
#include <cstring>

#include "xla/ffi/api/ffi.h"
#include "law.h"

namespace ffi = xla::ffi;

namespace {

using namespace jaxdem_law;

// The bits of the granular kernels' flags: the int64 attribute "flags" of the contact
// kernel and the int32 per boundary wf of the walls kernel. jaxdem/native/__init__.py
// holds the same values as GranularFlag (tests/test_native_flags.py checks that the two
// sides agree).
namespace granular_flag {
constexpr int kDamping = 1;     // the dashpot of Eq. 10
constexpr int kFriction = 2;    // friction: Eq. 5, or with kHistory the tangential spring
constexpr int kExclusive = 4;   // an intact bond masks its slot of the contact list
constexpr int kHistory = 8;     // the tangential spring with history (run.tangential)
constexpr int kRotations = 16;  // spins: contact-point slip and torques
constexpr int kRolling = 32;    // the rolling spring (rolling resistance)
constexpr int kBox = 64;        // the boundary is a box (else a plane)
}  // namespace granular_flag

constexpr int kBlock = 256;   // the particles of a block of plane gaps (walls kernel)

template <typename T>
inline T dot(const T* a, const T* b) {
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

// a x b by components (granular.cross)
template <typename T>
inline void cross(const T* a, const T* b, T* c) {
  c[0] = a[1] * b[2] - a[2] * b[1];
  c[1] = a[2] * b[0] - a[0] * b[2];
  c[2] = a[0] * b[1] - a[1] * b[0];
}

// w - (w . n) n (granular.tangential)
template <typename T>
inline void tangential(const T* w, const T* n, T* t) {
  const T wn = dot(w, n);
  for (int k = 0; k < 3; ++k) t[k] = w[k] - wn * n[k];
}

// One step of a spring-dashpot-slider of a closed contact (granular.spring_slider):
// from the stored displacement s0 [m], the unit normal n, the velocity vel [m/s],
// the stiffness k [N/m], the dashpot g [N s/m] and the Coulomb cap limit [N], the
// force f and the new displacement s; returns the stored energy k |s|^2 / 2.
template <typename T>
inline T spring_slider(const T* s0, const T* n, const T* vel, T dt, T k, T g, T limit, T* f, T* s) {
  const T l02 = dot(s0, s0);
  const T L0 = l02 > T(0) ? std::sqrt(l02) : T(0);
  T sp[3];
  tangential(s0, n, sp);
  const T lp2 = dot(sp, sp);
  const T keep = lp2 > T(0) ? L0 / std::sqrt(lp2) : T(1);   // the length kept
  for (int q = 0; q < 3; ++q) s[q] = sp[q] * keep + vel[q] * dt;
  for (int q = 0; q < 3; ++q) f[q] = -k * s[q] - g * vel[q];
  const T fa2 = dot(f, f);
  if (fa2 > T(0)) {
    const T fa = std::sqrt(fa2);
    if (fa > limit) {   // it slides: the spring alone carries the capped force
      const T cap = limit / fa;
      for (int q = 0; q < 3; ++q) f[q] = f[q] * cap, s[q] = -f[q] / k;
    }
  }
  return T(0.5) * k * dot(s, s);
}

// Granular contacts over the slots of a contact list (terms.contacts_granular).
// flags: granular_flag. omega (N, 3) with kRotations, else empty; tables: (9, nm * nm)
// pair-type coefficients e, ac, alpha, lam, zt, mu (derive.CONTACT_TABLE) and
// k_t / k_n, k_r / k_n, mu_r (zeros where unused); st, sr: the tangential (with
// kHistory and kFriction) and rolling (kRolling) springs of each slot (capacity, 3),
// else empty; dt (1). Returns the force and its dissipative part, the torques (with
// kRotations), (elastic energy of the normal law, the springs' energy) and the
// springs after the step (zero in every slot not in touch).
template <ffi::DataType DT>
ffi::Error GranularContacts(ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                            ffi::Buffer<DT> wb, ffi::Buffer<ffi::S32> idxb, ffi::Buffer<DT> radb,
                            ffi::Buffer<DT> massb, ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> tabb,
                            ffi::Buffer<ffi::S32> slotb, ffi::Buffer<ffi::PRED> intactb,
                            ffi::Buffer<DT> stb, ffi::Buffer<DT> srb, ffi::Buffer<DT> dtb,
                            ffi::ResultBuffer<DT> Fb, ffi::ResultBuffer<DT> Fdb,
                            ffi::ResultBuffer<DT> Tb, ffi::ResultBuffer<DT> eb,
                            ffi::ResultBuffer<DT> stnb, ffi::ResultBuffer<DT> srnb, int64_t flags) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t cap = idxb.element_count() / 2;
  const int64_t nt = tabb.element_count() / 9;
  const int nm = static_cast<int>(std::lround(std::sqrt(double(nt))));
  const bool damping = flags & granular_flag::kDamping, friction = flags & granular_flag::kFriction,
             exclusive = flags & granular_flag::kExclusive, rot = flags & granular_flag::kRotations,
             rolling = flags & granular_flag::kRolling;
  const bool hist = (flags & granular_flag::kHistory) && friction;
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data(),
          *__restrict v = vb.typed_data(), *__restrict w = wb.typed_data();
  const int32_t *__restrict I = idxb.typed_data(), *__restrict J = I + cap;
  const T *__restrict R = radb.typed_data(), *__restrict M = massb.typed_data(),
          *__restrict tab = tabb.typed_data();
  const int32_t* __restrict mat = matb.typed_data();
  const int32_t* __restrict slot = slotb.typed_data();
  const bool* __restrict intact = intactb.typed_data();
  const T *__restrict st = stb.typed_data(), *__restrict sr = srb.typed_data();
  const T dt = dtb.typed_data()[0];
  T* F = Fb->typed_data();
  T* Fd = Fdb->typed_data();
  T* Tq = Tb->typed_data();
  T* stn = stnb->typed_data();
  T* srn = srnb->typed_data();
  std::memset(F, 0, sizeof(T) * 3 * n);
  std::memset(Fd, 0, sizeof(T) * 3 * n);
  if (rot) std::memset(Tq, 0, sizeof(T) * 3 * n);
  if (hist) std::memset(stn, 0, sizeof(T) * 3 * cap);
  if (rolling) std::memset(srn, 0, sizeof(T) * 3 * cap);
  // particle i's force, dissipative part and torque as running sums, flushed when i
  // changes (the list is sorted by i)
  int64_t cur = -1;
  T fi[3] = {0, 0, 0}, gi[3] = {0, 0, 0}, ti[3] = {0, 0, 0};
  auto flush = [&]() {
    if (cur >= 0)
      for (int q = 0; q < 3; ++q) {
        F[3 * cur + q] += fi[q], Fd[3 * cur + q] += gi[q];
        if (rot) Tq[3 * cur + q] += ti[q];
      }
    for (int q = 0; q < 3; ++q) fi[q] = gi[q] = ti[q] = T(0);
  };
  double energy = 0.0, spring = 0.0;
  for (int64_t p = 0; p < cap; ++p) {
    const int64_t i = I[p], j = J[p];
    if (i >= n || j >= n) continue;
    if (exclusive && slot[p] >= 0 && intact[slot[p]]) continue;   // the bond acts instead
    T dx[3], dv[3];
    for (int k = 0; k < 3; ++k) dx[k] = (x0[3 * i + k] - x0[3 * j + k]) + (u[3 * i + k] - u[3 * j + k]);
    const T r2 = dot(dx, dx);
    const T rbar = T(0.5) * (R[i] + R[j]);
    const T r_e = T(2) * rbar;
    if (!(r2 > T(0)) || !(r2 < r_e * r_e)) continue;   // apart: no force, no spring
    const T r = std::sqrt(r2);
    if (!(r < r_e)) continue;
    const T nrm[3] = {dx[0] / r, dx[1] / r, dx[2] / r};
    for (int k = 0; k < 3; ++k) dv[k] = v[3 * i + k] - v[3 * j + k];
    const T Ri = R[i], Rj = R[j];
    if (rot) {   // the slip of the contact points
      T a[3], c[3];
      for (int k = 0; k < 3; ++k) a[k] = Ri * w[3 * i + k] + Rj * w[3 * j + k];
      cross(a, nrm, c);
      for (int k = 0; k < 3; ++k) dv[k] = dv[k] - c[k];
    }
    const int t = mat[i] * nm + mat[j];
    const T e = tab[t], ac = tab[nt + t], alpha = tab[2 * nt + t], lam = tab[3 * nt + t];
    const T di = T(2) * Ri, dj = T(2) * Rj;
    const T a0 = T(M_PI) * (di + dj) * (di + dj) / T(8);
    const T m_eff = M[i] * M[j] / (M[i] + M[j]);
    const T sm = std::sqrt(m_eff);
    const T ae = ac * a0 * e;
    const T kn = ae / r_e;
    T f[3], g[3];
    energy += double(contact_law(r, rbar, alpha, ae, kn, T(2) * lam * sm, T(2) * tab[4 * nt + t] * sm,
                                 tab[5 * nt + t], nrm, dv, damping, friction && !hist, f, g));
    const T pn = dot(f, nrm);   // the normal force: the Coulomb limits' |F_n|
    if (hist) {
      const T kt = tab[6 * nt + t] * kn;
      T vt[3], ft[3];
      tangential(dv, nrm, vt);
      spring += double(spring_slider(st + 3 * p, nrm, vt, dt, kt, T(2) * lam * std::sqrt(m_eff * kt),
                                     tab[5 * nt + t] * pn, ft, stn + 3 * p));
      for (int k = 0; k < 3; ++k) f[k] = f[k] + ft[k], g[k] = g[k] + ft[k];
    }
    if (i != cur) {
      flush();
      cur = i;
    }
    for (int k = 0; k < 3; ++k) {
      fi[k] += f[k], gi[k] += g[k];
      F[3 * j + k] -= f[k], Fd[3 * j + k] -= g[k];
    }
    if (rot) {   // -R n x f on both grains, the rolling couple +-R_eff n x F_r
      T c[3], tq_i[3], tq_j[3];
      cross(nrm, f, c);
      for (int k = 0; k < 3; ++k) tq_i[k] = Ri * -c[k], tq_j[k] = Rj * -c[k];
      if (rolling) {
        const T reff = Ri * Rj / (Ri + Rj);
        const T kr = tab[7 * nt + t] * kn;
        T wd[3], vr[3], fr[3], cp[3];
        for (int k = 0; k < 3; ++k) wd[k] = w[3 * i + k] - w[3 * j + k];
        cross(wd, nrm, vr);
        for (int k = 0; k < 3; ++k) vr[k] = reff * vr[k];
        spring += double(spring_slider(sr + 3 * p, nrm, vr, dt, kr, T(2) * lam * std::sqrt(m_eff * kr),
                                       tab[8 * nt + t] * pn, fr, srn + 3 * p));
        cross(nrm, fr, cp);
        for (int k = 0; k < 3; ++k) tq_i[k] = tq_i[k] + reff * cp[k], tq_j[k] = tq_j[k] - reff * cp[k];
      }
      for (int k = 0; k < 3; ++k) ti[k] += tq_i[k], Tq[3 * j + k] += tq_j[k];
    }
  }
  flush();
  eb->typed_data()[0] = T(energy);
  eb->typed_data()[1] = T(spring);
  return ffi::Error::Success();
}

// Rigid boundaries with the granular terms (terms.walls over terms._boundary), all of
// them in one pass. omega (N, 3) with kRotations, else empty; mp: (8, nm) per material
// e_prime, contact_area_factor, alpha, damping_ratio, viscosity_ratio,
// tangential_stiffness, rolling_stiffness, rolling_friction; wp: (B, 16) per boundary
// origin (3), shift (3), shape (3: the unit normal of a plane, the half size of a box),
// velocity (3), young, damping, viscosity (negative: the material's), friction; wf: (B)
// granular_flag per boundary (dashpot, friction, its tangential spring, rotations,
// rolling, box); st, sr: the springs of each particle at each boundary (B, N, 3) or
// empty; dt (1). Returns the force and its dissipative part, the torques, each
// boundary's reaction, (elastic energy, sum f . V_b, sum f_d . V_b, the springs'
// energy) and the springs after the step. A plane's gaps are computed for blocks of
// kBlock particles in one vectorised pass, and a block none of which touches it is
// skipped (as kernels.cc's walls kernel).
template <ffi::DataType DT>
ffi::Error GranularWalls(ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                         ffi::Buffer<DT> wb, ffi::Buffer<DT> radb, ffi::Buffer<DT> massb,
                         ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> mpb, ffi::Buffer<DT> wpb,
                         ffi::Buffer<ffi::S32> wfb, ffi::Buffer<DT> stb, ffi::Buffer<DT> srb,
                         ffi::Buffer<DT> dtb, ffi::ResultBuffer<DT> Fb, ffi::ResultBuffer<DT> Fdb,
                         ffi::ResultBuffer<DT> Tb, ffi::ResultBuffer<DT> reb,
                         ffi::ResultBuffer<DT> scb, ffi::ResultBuffer<DT> stnb,
                         ffi::ResultBuffer<DT> srnb) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t nm = mpb.element_count() / 8;
  const int64_t nw = wfb.element_count();
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data(),
          *__restrict v = vb.typed_data(), *__restrict om = wb.typed_data();
  const T *__restrict R = radb.typed_data(), *__restrict M = massb.typed_data();
  const int32_t* __restrict mat = matb.typed_data();
  const T *__restrict mp = mpb.typed_data(), *__restrict wp = wpb.typed_data();
  const int32_t* __restrict wf = wfb.typed_data();
  const T *__restrict st = stb.typed_data(), *__restrict sr = srb.typed_data();
  const T dt = dtb.typed_data()[0];
  T* F = Fb->typed_data();
  T* Fd = Fdb->typed_data();
  T* Tq = Tb->typed_data();
  T* react = reb->typed_data();
  T* stn = stnb->typed_data();
  T* srn = srnb->typed_data();
  std::memset(F, 0, sizeof(T) * 3 * n);
  std::memset(Fd, 0, sizeof(T) * 3 * n);
  if (Tb->element_count()) std::memset(Tq, 0, sizeof(T) * 3 * n);
  if (stnb->element_count()) std::memset(stn, 0, sizeof(T) * stnb->element_count());
  if (srnb->element_count()) std::memset(srn, 0, sizeof(T) * srnb->element_count());
  double energy = 0.0, p_bound = 0.0, p_diss = 0.0, spring = 0.0;
  alignas(64) T hb[kBlock];   // a plane: the gaps of a block of particles
  for (int64_t b = 0; b < nw; ++b) {
    T wl[16];   // a local copy: the stores to F cannot alias it
    std::memcpy(wl, wp + 16 * b, sizeof(wl));
    const int fl = wf[b];
    const bool damping = fl & granular_flag::kDamping, friction = fl & granular_flag::kFriction,
               box = fl & granular_flag::kBox, rot = fl & granular_flag::kRotations,
               rolling = fl & granular_flag::kRolling;
    const bool hist = (fl & granular_flag::kHistory) && friction;
    const T* st_b = st + 3 * n * b;
    const T* sr_b = sr + 3 * n * b;
    T* stn_b = stn + 3 * n * b;
    T* srn_b = srn + 3 * n * b;
    double rx = 0.0, ry = 0.0, rz = 0.0;
    for (int64_t i = 0; i < n; ++i) {
      T nrm[3], h;
      if (!box) {
        if (i % kBlock == 0) {   // the gaps of the next block, vectorised
          const int64_t m = n - i < kBlock ? n - i : kBlock;
          T touch = T(0);   // 1 where a particle of the block touches
#pragma omp simd reduction(max : touch)
          for (int64_t q = 0; q < m; ++q) {
            hb[q] = plane_gap(x0 + 3 * (i + q), u + 3 * (i + q), wl);
            touch = hb[q] < R[i + q] ? T(1) : touch;
          }
          if (touch == T(0)) {   // none touches: the next block
            i += m - 1;
            continue;
          }
        }
        h = hb[i % kBlock];
        if (!(h < R[i])) continue;
        nrm[0] = wl[6], nrm[1] = wl[7], nrm[2] = wl[8];
      } else {
        T rel[3];
        for (int k = 0; k < 3; ++k) rel[k] = (x0[3 * i + k] - wl[k]) + (u[3 * i + k] - wl[3 + k]);
        h = box_gap(rel, wl + 6, nrm);
        if (!(h < R[i])) continue;
      }
      const int m = mat[i];
      const T Ri = R[i];
      const auto [alpha, ae, lam, zt, sm] = wall_coefficients(mp, nm, m, wl, Ri, M[i]);
      const T kn = ae / Ri;
      T dv[3], f[3], g[3];
      for (int k = 0; k < 3; ++k) dv[k] = v[3 * i + k] - wl[9 + k];
      if (rot) {   // the slip of the contact point (granular.wall_slip_velocity)
        T a[3], c[3];
        for (int k = 0; k < 3; ++k) a[k] = Ri * om[3 * i + k];
        cross(a, nrm, c);
        for (int k = 0; k < 3; ++k) dv[k] = dv[k] - c[k];
      }
      // the mirror image: Phi_c(2h) / 2 of a pair of radius R
      energy += double(T(0.5) * contact_law(T(2) * h, Ri, alpha, ae, kn, T(2) * lam * sm, T(2) * zt * sm,
                                            wl[15], nrm, dv, damping, friction && !hist, f, g));
      const T pn = dot(f, nrm);
      if (hist) {
        const T kt = mp[5 * nm + m] * kn;
        T vt[3], ft[3];
        tangential(dv, nrm, vt);
        spring += double(spring_slider(st_b + 3 * i, nrm, vt, dt, kt, T(2) * lam * std::sqrt(M[i] * kt),
                                       wl[15] * pn, ft, stn_b + 3 * i));
        for (int k = 0; k < 3; ++k) f[k] = f[k] + ft[k], g[k] = g[k] + ft[k];
      }
      if (rot) {   // -R n x f, and the rolling couple R n x F_r
        T c[3], tq[3];
        cross(nrm, f, c);
        for (int k = 0; k < 3; ++k) tq[k] = Ri * -c[k];
        if (rolling) {
          const T kr = mp[6 * nm + m] * kn;
          T vr[3], fr[3], cp[3];
          cross(om + 3 * i, nrm, vr);
          for (int k = 0; k < 3; ++k) vr[k] = Ri * vr[k];
          spring += double(spring_slider(sr_b + 3 * i, nrm, vr, dt, kr, T(2) * lam * std::sqrt(M[i] * kr),
                                         mp[7 * nm + m] * pn, fr, srn_b + 3 * i));
          cross(nrm, fr, cp);
          for (int k = 0; k < 3; ++k) tq[k] = tq[k] + Ri * cp[k];
        }
        for (int k = 0; k < 3; ++k) Tq[3 * i + k] += tq[k];
      }
      for (int k = 0; k < 3; ++k) {
        F[3 * i + k] += f[k];
        Fd[3 * i + k] += g[k];
        p_bound += double(f[k] * wl[9 + k]);
        p_diss += double(g[k] * wl[9 + k]);
      }
      rx -= double(f[0]), ry -= double(f[1]), rz -= double(f[2]);
    }
    react[3 * b] = T(rx), react[3 * b + 1] = T(ry), react[3 * b + 2] = T(rz);
  }
  T* sc = scb->typed_data();
  sc[0] = T(energy), sc[1] = T(p_bound), sc[2] = T(p_diss), sc[3] = T(spring);
  return ffi::Error::Success();
}

}  // namespace

// FFI bindings: the argument and result buffers of each kernel, in order
#define ARG_T(DT) .Arg<ffi::Buffer<DT>>()
#define ARG_I .Arg<ffi::Buffer<ffi::S32>>()
#define RET_T(DT) .Ret<ffi::Buffer<DT>>()
#define JAXDEM_GRANULAR_CONTACTS(NAME, DT)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                                \
      NAME, GranularContacts<DT>,                                                               \
      ffi::Ffi::Bind() ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT) ARG_T(DT) ARG_I   \
          ARG_T(DT) ARG_I.Arg<ffi::Buffer<ffi::PRED>>() ARG_T(DT) ARG_T(DT) ARG_T(DT) RET_T(DT) \
              RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT).Attr<int64_t>("flags"));
#define JAXDEM_GRANULAR_WALLS(NAME, DT)                                                         \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                                \
      NAME, GranularWalls<DT>,                                                                  \
      ffi::Ffi::Bind() ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I        \
          ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT) ARG_T(DT) ARG_T(DT) RET_T(DT) RET_T(DT) RET_T(DT) \
              RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT));


// the handlers of the library's precision and of the object's part (JAXDEM_PRECISION,
// JAXDEM_PART: law.h): the contacts, then the boundaries
#if JAXDEM_F32 && JAXDEM_PART0
JAXDEM_GRANULAR_CONTACTS(JaxdemGranularContactsF32, ffi::F32)
#endif
#if JAXDEM_F32 && JAXDEM_PART1
JAXDEM_GRANULAR_WALLS(JaxdemGranularWallsF32, ffi::F32)
#endif
#if JAXDEM_F64 && JAXDEM_PART0
JAXDEM_GRANULAR_CONTACTS(JaxdemGranularContactsF64, ffi::F64)
#endif
#if JAXDEM_F64 && JAXDEM_PART1
JAXDEM_GRANULAR_WALLS(JaxdemGranularWallsF64, ffi::F64)
#endif
