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
//
// Threads: both kernels split their work over XLA's intra-op pool as kernels.cc's
// contact and walls kernels do (parallel.h): the contact slots into runs cut where i
// changes, the particles into blocks. A spring (of a slot, of a particle at a
// boundary) is computed and written by the one part that owns it, so the springs are
// the same for any thread count; the per-particle sums and the energies are regrouped
// by part, in part order (deterministic, equal to one thread to round-off).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"
#include "bindings.h"
#include "law.h"
#include "parallel.h"

namespace ffi = xla::ffi;
using jaxdem::PairParts;
using jaxdem::PartRows;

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

// The inputs of the granular contact kernel (GranularContacts).
template <typename T>
struct GranularInputs {
  const T *x0, *u, *v, *w, *R, *M, *tab, *st, *sr;
  const int32_t *I, *J, *mat, *slot;
  const bool* intact;
  T dt;
  int64_t n, nt;
  int nm;
  bool damping, friction, exclusive, rot, rolling, hist;
};

// The slots [p0, p1) of the granular contact kernel (one part of it): the force, its
// dissipative part and (with rotations) the torque added into the rows F, Fd, Tq
// (jaxdem::PartRows: the part's own rows in place, the others in its halo), the
// springs of these slots written to stn, srn (zero where not in touch: each slot is
// the part's alone). Returns (elastic energy of the normal law, springs' energy).
template <typename T, typename Rows>
std::pair<double, double> granular_contacts_part(const GranularInputs<T>& in, int64_t p0, int64_t p1,
                                                 const Rows F, const Rows Fd, const Rows Tq, T* stn,
                                                 T* srn) {
  const T *__restrict x0 = in.x0, *__restrict u = in.u, *__restrict v = in.v, *__restrict w = in.w;
  const T *__restrict R = in.R, *__restrict M = in.M, *__restrict tab = in.tab;
  const T *__restrict st = in.st, *__restrict sr = in.sr;
  const int32_t *__restrict I = in.I, *__restrict J = in.J, *__restrict mat = in.mat, *__restrict slot = in.slot;
  const bool* __restrict intact = in.intact;
  const int64_t n = in.n, nt = in.nt;
  const int nm = in.nm;
  const bool damping = in.damping, friction = in.friction, exclusive = in.exclusive, rot = in.rot,
             rolling = in.rolling, hist = in.hist;
  const T dt = in.dt;
  if (hist) std::memset(stn + 3 * p0, 0, sizeof(T) * 3 * (p1 - p0));
  if (rolling) std::memset(srn + 3 * p0, 0, sizeof(T) * 3 * (p1 - p0));
  // particle i's force, dissipative part and torque as running sums, flushed when i
  // changes (the list is sorted by i)
  int64_t cur = -1;
  T fi[3] = {0, 0, 0}, gi[3] = {0, 0, 0}, ti[3] = {0, 0, 0};
  auto flush = [&]() {
    if (cur >= 0) {
      T *a = F.row(cur), *b = Fd.row(cur);
      for (int q = 0; q < 3; ++q) a[q] += fi[q], b[q] += gi[q];
      if (rot) {
        T* c = Tq.row(cur);
        for (int q = 0; q < 3; ++q) c[q] += ti[q];
      }
    }
    for (int q = 0; q < 3; ++q) fi[q] = gi[q] = ti[q] = T(0);
  };
  double energy = 0.0, spring = 0.0;
  for (int64_t p = p0; p < p1; ++p) {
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
    {
      T *a = F.row(j), *b = Fd.row(j);
      for (int k = 0; k < 3; ++k) {
        fi[k] += f[k], gi[k] += g[k];
        a[k] -= f[k], b[k] -= g[k];
      }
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
      T* c_j = Tq.row(j);
      for (int k = 0; k < 3; ++k) ti[k] += tq_i[k], c_j[k] += tq_j[k];
    }
  }
  flush();
  return {energy, spring};
}

// Granular contacts over the slots of a contact list (terms.contacts_granular).
// flags: granular_flag. omega (N, 3) with kRotations, else empty; tables: (9, nm * nm)
// pair-type coefficients e, ac, alpha, lam, zt, mu (derive.CONTACT_TABLE) and
// k_t / k_n, k_r / k_n, mu_r (zeros where unused); st, sr: the tangential (with
// kHistory and kFriction) and rolling (kRolling) springs of each slot (capacity, 3),
// else empty; dt (1). Returns the force and its dissipative part, the torques (with
// kRotations), (elastic energy of the normal law, the springs' energy) and the
// springs after the step (zero in every slot not in touch). The slots are split into
// parts as kernels.cc's contact kernel splits them (parallel.h): each part owns its
// slots' springs and its rows, the other rows it touches summed in part order after.
template <ffi::DataType DT>
ffi::Error GranularContacts(ffi::ThreadPool pool, ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub,
                            ffi::Buffer<DT> vb, ffi::Buffer<DT> wb, ffi::Buffer<ffi::S32> idxb,
                            ffi::Buffer<DT> radb, ffi::Buffer<DT> massb, ffi::Buffer<ffi::S32> matb,
                            ffi::Buffer<DT> tabb, ffi::Buffer<ffi::S32> slotb,
                            ffi::Buffer<ffi::PRED> intactb, ffi::Buffer<DT> stb, ffi::Buffer<DT> srb,
                            ffi::Buffer<DT> dtb, ffi::ResultBuffer<DT> Fb, ffi::ResultBuffer<DT> Fdb,
                            ffi::ResultBuffer<DT> Tb, ffi::ResultBuffer<DT> eb,
                            ffi::ResultBuffer<DT> stnb, ffi::ResultBuffer<DT> srnb, int64_t flags) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t cap = idxb.element_count() / 2;
  const int64_t nt = tabb.element_count() / 9;
  const bool friction = flags & granular_flag::kFriction, rot = flags & granular_flag::kRotations,
             rolling = flags & granular_flag::kRolling;
  const bool hist = (flags & granular_flag::kHistory) && friction;
  const int32_t* I = idxb.typed_data();
  const GranularInputs<T> in{x0b.typed_data(), ub.typed_data(), vb.typed_data(), wb.typed_data(),
                             radb.typed_data(), massb.typed_data(), tabb.typed_data(), stb.typed_data(),
                             srb.typed_data(), I, I + cap, matb.typed_data(), slotb.typed_data(),
                             intactb.typed_data(), dtb.typed_data()[0], n, nt,
                             static_cast<int>(std::lround(std::sqrt(double(nt)))),
                             bool(flags & granular_flag::kDamping), friction,
                             bool(flags & granular_flag::kExclusive), rot, rolling, hist};
  T* stn = stnb->typed_data();
  T* srn = srnb->typed_data();
  const PairParts parts(in.I, in.J, cap, n);
  // the trailing empty slots no part takes: no spring
  const int64_t tail = parts.begin[parts.parts];
  if (hist) std::memset(stn + 3 * tail, 0, sizeof(T) * 3 * (cap - tail));
  if (rolling) std::memset(srn + 3 * tail, 0, sizeof(T) * 3 * (cap - tail));
  std::vector<PartRows<T>> rF(parts.parts), rFd(parts.parts), rT(parts.parts);
  std::vector<std::pair<double, double>> sums(parts.parts);
  jaxdem::parallel_for(pool, parts.parts, [&](int t) {
    const auto r = parts.range(t, in.I, in.J, n);
    rF[t].init(Fb->typed_data(), 3, r);
    rFd[t].init(Fdb->typed_data(), 3, r);
    rT[t].init(rot ? Tb->typed_data() : nullptr, 3, r);
    if (parts.parts > 1)   // own rows in place, the others in the halos
      sums[t] = granular_contacts_part<T>(in, r.p0, r.p1, rF[t].template view<3>(), rFd[t].template view<3>(),
                                          rT[t].template view<3>(), stn, srn);
    else   // one part owns every row: the serial loop
      sums[t] = granular_contacts_part<T>(in, r.p0, r.p1, rF[t].template whole<3>(), rFd[t].template whole<3>(),
                                          rT[t].template whole<3>(), stn, srn);
  });
  jaxdem::reduce(pool, rF, n);
  jaxdem::reduce(pool, rFd, n);
  jaxdem::reduce(pool, rT, n);
  double energy = 0.0, spring = 0.0;
  for (const auto& [e, s] : sums) energy += e, spring += s;
  eb->typed_data()[0] = T(energy);
  eb->typed_data()[1] = T(spring);
  return ffi::Error::Success();
}

// The inputs of the granular walls kernel (GranularWalls).
template <typename T>
struct GranularWallInputs {
  const T *x0, *u, *v, *om, *R, *M, *mp, *wp, *st, *sr;
  const int32_t *mat, *wf;
  T dt;
  int64_t n, nm, nw;
  T *F, *Fd, *Tq, *stn, *srn;
  bool has_T, has_st, has_sr;
};

// The particles [i0, i1) of the granular walls kernel (one part of it, whole blocks of
// kBlock): their rows of the force, its dissipative part and the torque and their
// springs at every boundary; into sum (4 + 3 B) the part's elastic energy,
// sum f . V_b, sum f_d . V_b, the springs' energy and each boundary's reaction. The
// inputs are read into locals first (restrict: the stores into the rows do not alias
// them).
template <typename T>
void granular_walls_part(const GranularWallInputs<T>& in, int64_t i0, int64_t i1, double* sum) {
  const T *__restrict x0 = in.x0, *__restrict u = in.u, *__restrict v = in.v, *__restrict om = in.om;
  const T *__restrict R = in.R, *__restrict M = in.M, *__restrict mp = in.mp, *__restrict wp = in.wp;
  const T *__restrict st = in.st, *__restrict sr = in.sr;
  const int32_t *__restrict mat = in.mat, *__restrict wf = in.wf;
  const T dt = in.dt;
  const int64_t n = in.n, nm = in.nm, nw = in.nw;
  T *__restrict F = in.F, *__restrict Fd = in.Fd, *__restrict Tq = in.Tq, *__restrict stn = in.stn,
    *__restrict srn = in.srn;
  const bool has_T = in.has_T, has_st = in.has_st, has_sr = in.has_sr;
  std::memset(F + 3 * i0, 0, sizeof(T) * 3 * (i1 - i0));
  std::memset(Fd + 3 * i0, 0, sizeof(T) * 3 * (i1 - i0));
  if (has_T) std::memset(Tq + 3 * i0, 0, sizeof(T) * 3 * (i1 - i0));
  for (int64_t b = 0; b < nw; ++b) {   // the part's particles' springs at every boundary
    if (has_st) std::memset(stn + 3 * (n * b + i0), 0, sizeof(T) * 3 * (i1 - i0));
    if (has_sr) std::memset(srn + 3 * (n * b + i0), 0, sizeof(T) * 3 * (i1 - i0));
  }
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
    for (int64_t i = i0; i < i1; ++i) {
      T nrm[3], h;
      if (!box) {
        if ((i - i0) % kBlock == 0) {   // the gaps of the next block, vectorised
          const int64_t m = i1 - i < kBlock ? i1 - i : kBlock;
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
        h = hb[(i - i0) % kBlock];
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
    sum[4 + 3 * b] = rx, sum[5 + 3 * b] = ry, sum[6 + 3 * b] = rz;
  }
  sum[0] = energy, sum[1] = p_bound, sum[2] = p_diss, sum[3] = spring;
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
// skipped. The particles are split into parts of whole blocks as kernels.cc's walls
// kernel splits them (parallel.h): each part owns its particles' rows and springs;
// the energies, powers and reactions are per-part sums in double, added in part order.
template <ffi::DataType DT>
ffi::Error GranularWalls(ffi::ThreadPool pool, ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub,
                         ffi::Buffer<DT> vb, ffi::Buffer<DT> wb, ffi::Buffer<DT> radb,
                         ffi::Buffer<DT> massb, ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> mpb,
                         ffi::Buffer<DT> wpb, ffi::Buffer<ffi::S32> wfb, ffi::Buffer<DT> stb,
                         ffi::Buffer<DT> srb, ffi::Buffer<DT> dtb, ffi::ResultBuffer<DT> Fb,
                         ffi::ResultBuffer<DT> Fdb, ffi::ResultBuffer<DT> Tb,
                         ffi::ResultBuffer<DT> reb, ffi::ResultBuffer<DT> scb,
                         ffi::ResultBuffer<DT> stnb, ffi::ResultBuffer<DT> srnb) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t nm = mpb.element_count() / 8;
  const int64_t nw = wfb.element_count();
  const GranularWallInputs<T> in{x0b.typed_data(), ub.typed_data(), vb.typed_data(), wb.typed_data(),
                                 radb.typed_data(), massb.typed_data(), mpb.typed_data(), wpb.typed_data(),
                                 stb.typed_data(), srb.typed_data(), matb.typed_data(), wfb.typed_data(),
                                 dtb.typed_data()[0], n, nm, nw, Fb->typed_data(), Fdb->typed_data(),
                                 Tb->typed_data(), stnb->typed_data(), srnb->typed_data(),
                                 Tb->element_count() > 0, stnb->element_count() > 0,
                                 srnb->element_count() > 0};
  // a particle against a boundary, mostly the vectorised gap test: about 1/8 of a
  // pair's work (the measure of kernels.cc's walls kernel)
  const int parts = jaxdem::parts_for(n * std::max<int64_t>(nw, 1) / 8);
  const int64_t blocks = (n + kBlock - 1) / kBlock;
  const int64_t width = 4 + 3 * nw;   // energy, p_bound, p_diss, springs, reactions
  std::vector<double> sums(parts * width, 0.0);
  jaxdem::parallel_for(pool, parts, [&](int t) {
    const int64_t i0 = std::min(n, kBlock * (blocks * t / parts)),
                  i1 = std::min(n, kBlock * (blocks * (t + 1) / parts));
    granular_walls_part(in, i0, i1, sums.data() + t * width);
  });
  std::vector<double> total(width, 0.0);
  for (int t = 0; t < parts; ++t)
    for (int64_t k = 0; k < width; ++k) total[k] += sums[t * width + k];
  T* react = reb->typed_data();
  for (int64_t k = 0; k < 3 * nw; ++k) react[k] = T(total[4 + k]);
  T* sc = scb->typed_data();
  for (int k = 0; k < 4; ++k) sc[k] = T(total[k]);
  return ffi::Error::Success();
}

}  // namespace

#define JAXDEM_GRANULAR_CONTACTS(NAME, DT)                                                      \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                                \
      NAME, GranularContacts<DT>,                                                               \
      ffi::Ffi::Bind() CTX_POOL ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT) ARG_T(DT) ARG_I   \
          ARG_T(DT) ARG_I.Arg<ffi::Buffer<ffi::PRED>>() ARG_T(DT) ARG_T(DT) ARG_T(DT) RET_T(DT) \
              RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT).Attr<int64_t>("flags"));
#define JAXDEM_GRANULAR_WALLS(NAME, DT)                                                         \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                                \
      NAME, GranularWalls<DT>,                                                                  \
      ffi::Ffi::Bind() CTX_POOL ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I        \
          ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT) ARG_T(DT) ARG_T(DT) RET_T(DT) RET_T(DT) RET_T(DT) \
              RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT));


// the handlers of the library's precision and of the object's part (JAXDEM_PRECISION,
// JAXDEM_PART: bindings.h): the contacts, then the boundaries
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
