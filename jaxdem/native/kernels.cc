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
//   bar strain of Eq. 3, eps = u + u^2/2, u = (r - r_e) / r_e (of a bond, from its
//   reference vector d0 and displacement difference du without cancellation,
//   potential.bond_stretch: u = (2 d0.du + du.du) / ((r + r_e) r_e)); bar energy of Eq. 4,
//   A E' r_e (u^2/2 + u^3/6); the no-penetration barrier on s = r - r_ref + 2 delta;
//   the pair dashpot of Eq. 10 and the tangential force of Eq. 5.
#include <cmath>
#include <cstdint>
#include <algorithm>
#include <cstring>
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

// The bits of each kernel's flags (the int64 attribute "flags" of the contact and bond
// kernels, the int32 per boundary wf of the walls kernel): a bit means something
// different in each kernel, so each has its own names. jaxdem/native/__init__.py
// holds the same values as ContactFlag, BondFlag and WallFlag (kDamping there is
// DAMPING); tests/test_native_flags.py checks that the two sides agree and that no bit
// is tested here by its number. They are int, the type of an integer literal, so a
// test by name compiles to the instructions of the literal one.
namespace contact_flag {
constexpr int kDamping = 1;    // the pair dashpot of Eq. 10
constexpr int kFriction = 2;   // the tangential force of Eq. 5
constexpr int kExclusive = 4;  // an intact bond masks its slot of the contact list
}  // namespace contact_flag

namespace bond_flag {
constexpr int kDamping = 1;    // the bond dashpot
constexpr int kFracture = 2;   // the fracture test (bonds.break_bonds) first
constexpr int kHasD0 = 4;      // x0 is the reference, d0 = x0_i - x0_j (no x0 gathered)
}  // namespace bond_flag

namespace wall_flag {
constexpr int kDamping = 1;    // the dashpot of Eq. 10 against the boundary
constexpr int kFriction = 2;   // the tangential force of Eq. 5
constexpr int kBox = 4;        // a box (else a plane)
}  // namespace wall_flag

// Adds a pair's force f (and its dissipative part g) to particle j at once and to
// particle i through a running sum flushed when i changes: the lists are sorted by i,
// so this halves the read-modify-writes of the scatter. The rows are those of one
// part of the pass (jaxdem::PartRows: its own rows in place, others in its halo).
template <typename T, typename Rows>
struct Accumulator {
  const Rows F, Fd;
  int64_t cur = -1;
  T fi[3] = {0, 0, 0}, gi[3] = {0, 0, 0};
  Accumulator(Rows F_, Rows Fd_) : F(F_), Fd(Fd_) {}
  inline void flush() {
    if (cur >= 0) {
      T *a = F.row(cur), *b = Fd.row(cur);
      for (int q = 0; q < 3; ++q) a[q] += fi[q], b[q] += gi[q];
    }
    for (int q = 0; q < 3; ++q) fi[q] = T(0), gi[q] = T(0);
  }
  inline void add(int64_t i, int64_t j, const T* f, const T* g) {
    if (i != cur) {
      flush();
      cur = i;
    }
    T *a = F.row(j), *b = Fd.row(j);
    for (int q = 0; q < 3; ++q) {
      fi[q] += f[q], gi[q] += g[q];
      a[q] -= f[q], b[q] -= g[q];
    }
  }
};

// The per-particle virial W_i (N, 9) of a stress evaluation (terms: Contribution.virial,
// Eq. 9); nullptr when the caller gave no room for it (a (0,) buffer: a step). Each
// part of a kernel zeroes its own rows.
template <typename T, ffi::DataType DT>
inline T* virial_of(ffi::ResultBuffer<DT>& Wb, int64_t n) {
  return Wb->element_count() == 9 * n ? Wb->typed_data() : nullptr;
}

// -f (x) dx / 2 of a pair (force f on i, dx = x_i - x_j) to both particles (terms._virial).
template <typename T, typename Rows>
inline void add_virial(const Rows& W, int64_t i, int64_t j, const T* f, const T* dx) {
  T *wi = W.row(i), *wj = W.row(j);
  for (int a = 0; a < 3; ++a)
    for (int c = 0; c < 3; ++c) {
      const T w = T(-0.5) * f[a] * dx[c];
      wi[3 * a + c] += w, wj[3 * a + c] += w;
    }
}

// Granular contacts over the slots of a contact list (contacts.contact_pairs).
// flags: contact_flag (dashpot, Eq. 5 friction, intact bonds mask their slot).
// tables: (6, nm * nm) pair-type coefficients e, ac, alpha, lam, zt, mu.
// The inputs of the contact kernel.
template <typename T>
struct ContactInputs {
  const T *x0, *u, *v, *R, *M, *tab;
  const int32_t *I, *J, *mat, *slot;
  const bool* intact;
  int64_t n, nt;
  int nm;
  bool damping, friction, exclusive;
};

// The slots [p0, p1) of the contact kernel (one part of it), into the rows F, Fd and
// (with W) the virial; returns the elastic energy. The inputs are read into locals
// first (restrict: the stores into the rows do not alias them).
template <typename T, typename Rows3, typename Rows9>
double contacts_part(const ContactInputs<T>& in, int64_t p0, int64_t p1, const Rows3 F, const Rows3 Fd,
                     const Rows9* W) {
  const T *__restrict x0 = in.x0, *__restrict u = in.u, *__restrict v = in.v;
  const T *__restrict R = in.R, *__restrict M = in.M, *__restrict tab = in.tab;
  const int32_t *__restrict I = in.I, *__restrict J = in.J, *__restrict mat = in.mat, *__restrict slot = in.slot;
  const bool* __restrict intact = in.intact;
  const int64_t n = in.n, nt = in.nt;
  const int nm = in.nm;
  const bool damping = in.damping, friction = in.friction, exclusive = in.exclusive;
  Accumulator<T, Rows3> acc(F, Fd);
  double energy = 0.0;
  for (int64_t p = p0; p < p1; ++p) {
    const int64_t i = I[p], j = J[p];
    if (i >= n || j >= n) continue;
    if (exclusive && slot[p] >= 0 && intact[slot[p]]) continue;   // the bond acts instead
    T dx[3], dv[3];
    for (int k = 0; k < 3; ++k) dx[k] = (x0[3 * i + k] - x0[3 * j + k]) + (u[3 * i + k] - u[3 * j + k]);
    const T r2 = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2];
    const T rbar = T(0.5) * (R[i] + R[j]);
    const T r_e = T(2) * rbar;
    if (!(r2 > T(0)) || !(r2 < r_e * r_e)) continue;   // apart: no force, no energy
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
    T f[3], g[3];
    energy += double(contact_law(r, rbar, alpha, ae, ae / r_e, T(2) * tab[3 * nt + t] * sm,
                                 T(2) * tab[4 * nt + t] * sm, tab[5 * nt + t], nrm, dv, damping,
                                 friction, f, g));
    acc.add(i, j, f, g);
    if (W) add_virial(*W, i, j, f, dx);
  }
  acc.flush();
  return energy;
}

template <ffi::DataType DT>
ffi::Error Contacts(ffi::ThreadPool pool, ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                    ffi::Buffer<ffi::S32> idxb, ffi::Buffer<DT> radb, ffi::Buffer<DT> massb,
                    ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> tabb, ffi::Buffer<ffi::S32> slotb,
                    ffi::Buffer<ffi::PRED> intactb, ffi::ResultBuffer<DT> Fb,
                    ffi::ResultBuffer<DT> Fdb, ffi::ResultBuffer<DT> eb, ffi::ResultBuffer<DT> Wb,
                    int64_t flags) {
  using T = ffi::NativeType<DT>;
  const int64_t n = radb.element_count();
  const int64_t cap = idxb.element_count() / 2;
  const int64_t nt = tabb.element_count() / 6;
  const int32_t* I = idxb.typed_data();
  const ContactInputs<T> in{x0b.typed_data(), ub.typed_data(), vb.typed_data(), radb.typed_data(),
                            massb.typed_data(), tabb.typed_data(), I, I + cap, matb.typed_data(),
                            slotb.typed_data(), intactb.typed_data(), n, nt,
                            static_cast<int>(std::lround(std::sqrt(double(nt)))),
                            bool(flags & contact_flag::kDamping), bool(flags & contact_flag::kFriction),
                            bool(flags & contact_flag::kExclusive)};
  T* W = virial_of<T>(Wb, n);
  const PairParts parts(in.I, in.J, cap, n);
  std::vector<PartRows<T>> rF(parts.parts), rFd(parts.parts), rW(parts.parts);
  std::vector<double> energies(parts.parts);
  jaxdem::parallel_for(pool, parts.parts, [&](int t) {
    const auto r = parts.range(t, in.I, in.J, n);
    rF[t].init(Fb->typed_data(), 3, r);
    rFd[t].init(Fdb->typed_data(), 3, r);
    rW[t].init(W, 9, r);
    if (parts.parts > 1) {   // own rows in place, the others in the halos
      const auto w = rW[t].template view<9>();
      energies[t] = contacts_part<T>(in, r.p0, r.p1, rF[t].template view<3>(), rFd[t].template view<3>(),
                                     W ? &w : nullptr);
    } else {   // one part owns every row: the serial loop
      const auto w = rW[t].template whole<9>();
      energies[t] = contacts_part<T>(in, r.p0, r.p1, rF[t].template whole<3>(), rFd[t].template whole<3>(),
                                     W ? &w : nullptr);
    }
  });
  jaxdem::reduce(pool, rF, n);
  jaxdem::reduce(pool, rFd, n);
  jaxdem::reduce(pool, rW, n);
  double energy = 0.0;
  for (const double e : energies) energy += e;
  eb->typed_data()[0] = T(energy);
  return ffi::Error::Success();
}

// The stretch u = (r - r_e) / r_e of a bond from its reference vector d0 and
// displacement difference du (potential.bond_stretch), r = |d0 + du|.
template <typename T>
inline T bond_stretch(T d0x, T d0y, T d0z, T dux, T duy, T duz, T r, T r_e) {
  // (2 d0 + du).du = 2 d0.du + du.du
  const T q = (T(2) * d0x + dux) * dux + (T(2) * d0y + duy) * duy + (T(2) * d0z + duz) * duz;
  return q / ((r + r_e) * r_e);
}

// One bond, scalar, with the barrier (the rare case of a bond compressed into it).
template <typename T>
inline void bond_one(const T* d0, const T* du, const T* ref, const T* w, const T* dv, T r_e, T rbar,
                     T ae, T alpha, T kd, T wt, bool damping, T* f, T* g, T& en) {
  const T dx[3] = {d0[0] + du[0], d0[1] + du[1], d0[2] + du[2]};
  const T r2 = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2];
  const bool ok = r2 > T(0);
  const T r = ok ? std::sqrt(r2) : r_e;
  const T inv = ok ? T(1) / r : T(0);
  const T r_ref = r_e < T(2) * rbar ? r_e : T(2) * rbar;
  const T uu = ok ? bond_stretch(ref[0], ref[1], ref[2], w[0], w[1], w[2], r, r_e) : T(0);
  T fb, ebar;
  barrier(r, r_ref, rbar, alpha, ae, fb, ebar);
  en = ok ? wt * (ae * r_e * (T(0.5) * uu * uu + uu * uu * uu * T(1.0 / 6.0)) + ebar) : T(0);
  const T fmag = -(ae * (uu + T(0.5) * uu * uu) + fb);
  const T fd = damping ? -kd * (dv[0] * dx[0] + dv[1] * dx[1] + dv[2] * dx[2]) * inv : T(0);
  const T ft = (fmag + fd) * wt * inv, fdw = fd * wt * inv;
  for (int k = 0; k < 3; ++k) f[k] = ft * dx[k], g[k] = fdw * dx[k];
}

constexpr int kBlock = 256;

// 4 lanes (x, y, z, 0) of a force on one particle, one register for float and double
// on AVX2: the bond kernel adds a bond's force and its dissipative part to a row
// (f, 0, f_d, 0) with two vector read-modify-writes. (A vector of 8 doubles, 64 bytes,
// would live on the stack: the stores of its lanes and the wide load after them
// stall the loop.)
template <typename T>
struct V4T;
template <>
struct V4T<float> {
  typedef float type __attribute__((vector_size(16)));
};
template <>
struct V4T<double> {
  typedef double type __attribute__((vector_size(32)));
};
template <typename T>
using V4 = typename V4T<T>::type;
template <typename T>
inline void add4(T* p, V4<T> x) {
  V4<T> y;
  std::memcpy(&y, p, sizeof(y));
  y += x;
  std::memcpy(p, &y, sizeof(y));
}

template <typename T>
struct BondBlock {
  const T *__restrict x0, *__restrict u, *__restrict v;
  const int32_t *__restrict I, *__restrict J;
  const T *__restrict re, *__restrict rb, *__restrict AE, *__restrict AL,
      *__restrict EC, *__restrict KD, *__restrict D0;
  const uint8_t* __restrict W;   // bool storage (0 or 1), as bytes: vectorises
  uint8_t* __restrict WN;
  int64_t nb;
  alignas(64) T fx[kBlock], fy[kBlock], fz[kBlock], gx[kBlock], gy[kBlock], gz[kBlock], en[kBlock];
  alignas(64) T bar[kBlock];   // nonzero: the barrier acts (redone in pass 2)
  alignas(64) T on[kBlock];    // 1: intact after the test
  T broken;                     // bonds the test broke in the block
};

// pass 1 of the bond kernel over bonds b0 .. b0 + m: branch free, vectorised
template <typename T, bool D, bool FR, bool H0>
void bonds_pass1(BondBlock<T>& p, int64_t b0, int m) {
  const T *__restrict x0 = p.x0, *__restrict u = p.u, *__restrict v = p.v;
  const int32_t *__restrict I = p.I, *__restrict J = p.J;
  const T *__restrict re = p.re, *__restrict rb = p.rb, *__restrict AE = p.AE, *__restrict AL = p.AL;
  const T *__restrict EC = p.EC, *__restrict KD = p.KD, *__restrict D0 = p.D0;
  const uint8_t* __restrict W = p.W;
  uint8_t* __restrict WN = p.WN;
  T broken = T(0);
  T *__restrict on = p.on, *__restrict fx = p.fx, *__restrict fy = p.fy, *__restrict fz = p.fz;
  T *__restrict gx = p.gx, *__restrict gy = p.gy, *__restrict gz = p.gz, *__restrict en = p.en;
  T* __restrict bar = p.bar;
  const int64_t nb = p.nb;
#pragma omp simd reduction(+ : broken)
  for (int q = 0; q < m; ++q) {
      // 32-bit offsets (3 N < 2^31, checked by the caller): gcc gathers with them
      const int64_t b = b0 + q;
      const int32_t i = 3 * I[b], j = 3 * J[b];
      // the reference bond vector and the displacement from it (potential.bond_stretch):
      // x0 the reference (H0), u_i - u_j; else (x0_i - x0_j - d0) + (u_i - u_j)
      const T rx = D0[b], ry = D0[nb + b], rz = D0[2 * nb + b];
      const T d0x = H0 ? rx : x0[i] - x0[j];
      const T d0y = H0 ? ry : x0[i + 1] - x0[j + 1];
      const T d0z = H0 ? rz : x0[i + 2] - x0[j + 2];
      const T dux = u[i] - u[j], duy = u[i + 1] - u[j + 1], duz = u[i + 2] - u[j + 2];
      const T dx = d0x + dux, dy = d0y + duy, dz = d0z + duz;
      const T wx = H0 ? dux : (d0x - rx) + dux, wy = H0 ? duy : (d0y - ry) + duy,
              wz = H0 ? duz : (d0z - rz) + duz;
      const T r2 = dx * dx + dy * dy + dz * dz;
      const T r_e = re[b], rbar = rb[b], ae = AE[b];
      // branch free and without conditional loads, so that the loop vectorises:
      // masks as T (1 or 0), r = r_e for coincident particles (force and energy 0)
      const T ok = r2 > T(0) ? T(1) : T(0);
      const T r = std::sqrt(r2 > T(0) ? r2 : r_e * r_e);
      const T inv = ok / r;
      const T uu = ok * bond_stretch(rx, ry, rz, wx, wy, wz, r, r_e);
      const T eps = uu + T(0.5) * uu * uu;
      const T w_prev = T(W[b]), eps_c = EC[b];
      const T wt = FR ? w_prev * (eps < eps_c ? T(1) : T(0)) : w_prev;
      on[q] = wt;
      WN[b] = uint8_t(wt);
      broken += w_prev - wt;
      const T r_ref = r_e < T(2) * rbar ? r_e : T(2) * rbar;
      const T delta = AL[b] * rbar;
      bar[q] = r - r_ref + delta < T(0) ? ok * wt : T(0);   // s = r - r_ref + 2 delta < delta
      en[q] = ok * wt * (ae * r_e * (T(0.5) * uu * uu + uu * uu * uu * T(1.0 / 6.0)));
      T fd = T(0);
      if constexpr (D) {
        const T vx = v[i] - v[j], vy = v[i + 1] - v[j + 1], vz = v[i + 2] - v[j + 2];
        fd = -KD[b] * (vx * dx + vy * dy + vz * dz) * inv;
      }
      const T ft = (-(ae * eps) + fd) * wt * inv, fdw = fd * wt * inv;
      fx[q] = ft * dx, fy[q] = ft * dy, fz[q] = ft * dz;
      gx[q] = fdw * dx, gy[q] = fdw * dy, gz[q] = fdw * dz;
    }
  p.broken = broken;
}

// pass 1 for the bond_flag set F (dashpot, fracture test, d0 given), chosen once per
// call from kPass1, which has one entry per subset of the three flags
static_assert((bond_flag::kDamping | bond_flag::kFracture | bond_flag::kHasD0) == 7,
              "kPass1 is indexed by the bond flags: they must be the bits 1, 2 and 4");
template <typename T, int F>
void bonds_pass1_f(BondBlock<T>& p, int64_t b0, int m) {
  bonds_pass1<T, (F & bond_flag::kDamping) != 0, (F & bond_flag::kFracture) != 0,
              (F & bond_flag::kHasD0) != 0>(p, b0, m);
}
template <typename T>
constexpr void (*kPass1[8])(BondBlock<T>&, int64_t, int) = {
    bonds_pass1_f<T, 0>, bonds_pass1_f<T, 1>, bonds_pass1_f<T, 2>, bonds_pass1_f<T, 3>,
    bonds_pass1_f<T, 4>, bonds_pass1_f<T, 5>, bonds_pass1_f<T, 6>, bonds_pass1_f<T, 7>};

// The bonds [b_lo, b_hi) of the bond kernel (one part of it): pass 1 by blocks, then
// the forces added to the rows G (the part's own in place, others in its halo), the
// bonds inside the barrier redone scalar. Every input is read into a local first, so
// that the vector stores into G cannot make the loop reload them.
template <typename T, typename Rows>
void bonds_part(BondBlock<T>& P, void (*pass1)(BondBlock<T>&, int64_t, int), int64_t b_lo, int64_t b_hi,
                const Rows G, bool damping, bool has_d0, double& energy_out, int32_t& broken_out) {
  const T *__restrict x0 = P.x0, *__restrict u = P.u, *__restrict v = P.v;
  const int32_t *__restrict I = P.I, *__restrict J = P.J;
  const T *__restrict re = P.re, *__restrict rb = P.rb, *__restrict AE = P.AE, *__restrict AL = P.AL,
          *__restrict KD = P.KD, *__restrict D0 = P.D0;
  const int64_t nb = P.nb;
  T *fx = P.fx, *fy = P.fy, *fz = P.fz, *gx = P.gx, *gy = P.gy, *gz = P.gz, *en = P.en;
  const T *bar = P.bar, *on = P.on;
  // particle i's running sum (the bonds are sorted by i), flushed when i changes
  V4<T> acc_f = {}, acc_g = {};
  int64_t cur = -1;
  int32_t broken = 0;
  double energy = 0.0;
  for (int64_t b0 = b_lo; b0 < b_hi; b0 += kBlock) {
    const int m = b_hi - b0 < kBlock ? int(b_hi - b0) : kBlock;
    pass1(P, b0, m);
    broken += int32_t(P.broken);
    for (int q = 0; q < m; ++q) {
      const int64_t b = b0 + q, i = I[b], j = J[b];
      if (bar[q] != T(0)) {   // inside the barrier: the whole bond again, scalar
        T d0[3], du[3], ref[3], w[3], dv[3], f[3], g[3], e;
        for (int k = 0; k < 3; ++k) {
          ref[k] = D0[k * nb + b];
          d0[k] = has_d0 ? ref[k] : x0[3 * i + k] - x0[3 * j + k];
          du[k] = u[3 * i + k] - u[3 * j + k];
          w[k] = has_d0 ? du[k] : (d0[k] - ref[k]) + du[k];
          dv[k] = v[3 * i + k] - v[3 * j + k];
        }
        bond_one(d0, du, ref, w, dv, re[b], rb[b], AE[b], AL[b], KD[b], on[q], damping, f, g, e);
        fx[q] = f[0], fy[q] = f[1], fz[q] = f[2], gx[q] = g[0], gy[q] = g[1], gz[q] = g[2], en[q] = e;
      }
      energy += double(en[q]);
      const V4<T> f = {fx[q], fy[q], fz[q], T(0)}, g = {gx[q], gy[q], gz[q], T(0)};
      if (i != cur) {
        if (cur >= 0) add4(G.row(cur), acc_f), add4(G.row(cur) + 4, acc_g);
        acc_f = V4<T>{}, acc_g = V4<T>{};
        cur = i;
      }
      acc_f += f, acc_g += g;
      T* rj = G.row(j);
      add4(rj, -f), add4(rj + 4, -g);
    }
  }
  if (cur >= 0) add4(G.row(cur), acc_f), add4(G.row(cur) + 4, acc_g);
  energy_out = energy;
  broken_out = broken;
}

// Bonds (contacts.bond_pairs, sharp criterion) with the fracture test of
// bonds.break_bonds: a bond intact before (w_prev = 1) stays intact while its strain
// eps = u + u^2/2 < eps_c (bond_flag::kFracture), and only intact bonds act. flags:
// bond_flag (dashpot, fracture test, d0 given). kd = c sqrt(ae / r_e) (the dashpot)
// is a constant of the bond; d0 (3, nb) the reference bond vectors X_i - X_j
// (r_e = |d0|), constant over a run; with bond_flag::kHasD0 x0 is the reference
// (d0 = x0_i - x0_j) and is not gathered, else x0 is gathered and the displacement from
// the reference is (x0_i - x0_j - d0) + (u_i - u_j).
// Pass 1 (vectorised, blocks of 256 bonds) evaluates the bar, pass 2 adds the forces to
// the particles and redoes, scalar, the rare bonds the barrier acts on. Returns the
// force and its dissipative part on every particle as (N, 8) rows (F, 0, F_d, 0),
// the energy of the intact bonds,
// the bond status after the test (true: intact) and the number of bonds it broke.
template <ffi::DataType DT>
ffi::Error Bonds(ffi::ThreadPool pool, ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                 ffi::Buffer<ffi::S32> ib, ffi::Buffer<ffi::S32> jb, ffi::Buffer<DT> reb,
                 ffi::Buffer<DT> rbarb, ffi::Buffer<DT> aeb, ffi::Buffer<DT> alphab,
                 ffi::Buffer<ffi::PRED> wb, ffi::Buffer<DT> epscb, ffi::Buffer<DT> kdb,
                 ffi::Buffer<DT> d0b, ffi::ResultBuffer<DT> Gb,
                 ffi::ResultBuffer<DT> ebb, ffi::ResultBuffer<ffi::PRED> wnb,
                 ffi::ResultBuffer<ffi::S32> nbrokenb, int64_t flags) {
  using T = ffi::NativeType<DT>;
  const int64_t n = x0b.element_count() / 3;
  const int64_t nb = ib.element_count();
  const bool damping = flags & bond_flag::kDamping, fracture = flags & bond_flag::kFracture,
             has_d0 = flags & bond_flag::kHasD0;
  const T *__restrict x0 = x0b.typed_data(), *__restrict u = ub.typed_data(),
          *__restrict v = vb.typed_data();
  const int32_t *__restrict I = ib.typed_data(), *__restrict J = jb.typed_data();
  const T *__restrict re = reb.typed_data(), *__restrict rb = rbarb.typed_data(),
          *__restrict AE = aeb.typed_data(), *__restrict AL = alphab.typed_data();
  const T *__restrict EC = epscb.typed_data(), *__restrict KD = kdb.typed_data(),
          *__restrict D0 = d0b.typed_data();
  const bool* __restrict W = wb.typed_data();
  bool* __restrict WN = wnb->typed_data();
  const auto pass1 = kPass1<T>[(damping ? bond_flag::kDamping : 0) | (fracture ? bond_flag::kFracture : 0) |
                               (has_d0 ? bond_flag::kHasD0 : 0)];
  const PairParts parts(I, J, nb, n);
  std::vector<PartRows<T>> rG(parts.parts);
  std::vector<double> energies(parts.parts);
  std::vector<int32_t> brokens(parts.parts);
  jaxdem::parallel_for(pool, parts.parts, [&](int t) {
    const auto r = parts.range(t, I, J, n);
    rG[t].init(Gb->typed_data(), 8, r);
    std::unique_ptr<BondBlock<T>> P(new BondBlock<T>{
        x0, u, v, I, J, re, rb, AE, AL, EC, KD, D0, reinterpret_cast<const uint8_t*>(W),
        reinterpret_cast<uint8_t*>(WN), nb});
    if (parts.parts > 1)   // own rows in place, the others in the halo
      bonds_part(*P, pass1, r.p0, r.p1, rG[t].template view<8>(), damping, has_d0,
                 energies[t], brokens[t]);
    else   // one part owns every row: the serial loop
      bonds_part(*P, pass1, r.p0, r.p1, rG[t].template whole<8>(), damping, has_d0,
                 energies[t], brokens[t]);
  });
  jaxdem::reduce(pool, rG, n);
  double energy = 0.0;
  int32_t broken = 0;
  for (int t = 0; t < parts.parts; ++t) energy += energies[t], broken += brokens[t];
  ebb->typed_data()[0] = T(energy);
  nbrokenb->typed_data()[0] = broken;
  return ffi::Error::Success();
}

// Rigid boundaries (boundaries.wall_forces with Model._wall's coefficients), all of
// them in one pass. mp: (5, nm) per material e_prime, contact_area_factor, alpha,
// damping_ratio, viscosity_ratio. wp: (B, 16) per boundary origin (3), shift (3),
// shape (3: the unit normal of a plane, the half size of a box), velocity (3), young,
// damping, viscosity (negative: the material's), friction. wf: (B) wall_flag per
// boundary (dashpot, Eq. 5 friction, box). Returns the force and its dissipative part
// on every particle, each boundary's reaction, and (elastic energy, sum f . V_b,
// sum f_d . V_b).
template <ffi::DataType DT>
ffi::Error Walls(ffi::ThreadPool pool, ffi::Buffer<DT> x0b, ffi::Buffer<DT> ub, ffi::Buffer<DT> vb,
                 ffi::Buffer<DT> radb, ffi::Buffer<DT> massb, ffi::Buffer<ffi::S32> matb, ffi::Buffer<DT> mpb,
                 ffi::Buffer<DT> wpb, ffi::Buffer<ffi::S32> wfb, ffi::ResultBuffer<DT> Fb,
                 ffi::ResultBuffer<DT> Fdb, ffi::ResultBuffer<DT> reb, ffi::ResultBuffer<DT> scb,
                 ffi::ResultBuffer<DT> Wb) {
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
  T* W = virial_of<T>(Wb, n);
  // parts of whole blocks of particles, each owning its particles' rows; the sums over
  // particles (energy, powers, reactions) per part, added in part order
  // a particle against a boundary, mostly the vectorised gap test: about 1/8 of a pair's work
  const int parts = jaxdem::parts_for(n * std::max<int64_t>(nw, 1) / 8);
  const int64_t blocks = (n + kBlock - 1) / kBlock;
  std::vector<double> sums(parts * (3 + 3 * nw), 0.0);
  jaxdem::parallel_for(pool, parts, [&](int t) {
    const int64_t i0 = std::min(n, kBlock * (blocks * t / parts)), i1 = std::min(n, kBlock * (blocks * (t + 1) / parts));
    std::memset(F + 3 * i0, 0, sizeof(T) * 3 * (i1 - i0));
    std::memset(Fd + 3 * i0, 0, sizeof(T) * 3 * (i1 - i0));
    if (W) std::memset(W + 9 * i0, 0, sizeof(T) * 9 * (i1 - i0));
    double* sum = sums.data() + t * (3 + 3 * nw);   // energy, p_bound, p_diss, reactions
    double energy = 0.0, p_bound = 0.0, p_diss = 0.0;
    alignas(64) T hb[kBlock];   // a plane: the gaps of a block of particles (pass 1)
    for (int64_t b = 0; b < nw; ++b) {
      T w[16];   // a local copy: the stores to F cannot alias it
      std::memcpy(w, wp + 16 * b, sizeof(w));
      const bool damping = wf[b] & wall_flag::kDamping, friction = wf[b] & wall_flag::kFriction,
                 box = wf[b] & wall_flag::kBox;
      double rx = 0.0, ry = 0.0, rz = 0.0;
      for (int64_t i = i0; i < i1; ++i) {
        T rel[3], nrm[3], h;
        if (!box) {
          if ((i - i0) % kBlock == 0) {   // the gaps of the next block, vectorised
            const int64_t m = i1 - i < kBlock ? i1 - i : kBlock;
            T touch = T(0);   // 1 where a particle of the block touches
#pragma omp simd reduction(max : touch)
            for (int64_t q = 0; q < m; ++q) {
              const int64_t k = 3 * (i + q);
              hb[q] = plane_gap(x0 + k, u + k, w);
              touch = hb[q] < R[i + q] ? T(1) : touch;
            }
            if (touch == T(0)) {   // none touches: the next block
              i += m - 1;
              continue;
            }
          }
          h = hb[(i - i0) % kBlock];
          if (!(h < R[i])) continue;
          nrm[0] = w[6], nrm[1] = w[7], nrm[2] = w[8];
        } else {   // boundaries.box_distance
          for (int k = 0; k < 3; ++k) rel[k] = (x0[3 * i + k] - w[k]) + (u[3 * i + k] - w[3 + k]);
          h = box_gap(rel, w + 6, nrm);
          if (!(h < R[i])) continue;
        }
        const T Ri = R[i];
        const auto [alpha, ae, lam, zt, sm] = wall_coefficients(mp, nm, mat[i], w, Ri, M[i]);
        T dv[3], f[3], g[3];
        for (int k = 0; k < 3; ++k) dv[k] = v[3 * i + k] - w[9 + k];
        // the mirror image: Phi_c(2h) / 2 of a pair of radius R
        energy += double(T(0.5) * contact_law(T(2) * h, Ri, alpha, ae, ae / Ri, T(2) * lam * sm, T(2) * zt * sm,
                                              w[15], nrm, dv, damping, friction, f, g));
        for (int k = 0; k < 3; ++k) {
          F[3 * i + k] += f[k];
          Fd[3 * i + k] += g[k];
          p_bound += double(f[k] * w[9 + k]);
          p_diss += double(g[k] * w[9 + k]);
        }
        rx -= double(f[0]), ry -= double(f[1]), rz -= double(f[2]);
        if (W)   // -f (x) r_iw, r_iw = h n from the boundary to the centre
          for (int a = 0; a < 3; ++a)
            for (int c = 0; c < 3; ++c) W[9 * i + 3 * a + c] -= f[a] * h * nrm[c];
      }
      sum[3 + 3 * b] = rx, sum[4 + 3 * b] = ry, sum[5 + 3 * b] = rz;
    }
    sum[0] = energy, sum[1] = p_bound, sum[2] = p_diss;
  });
  std::vector<double> total(3 + 3 * nw, 0.0);
  for (int t = 0; t < parts; ++t)
    for (int64_t k = 0; k < 3 + 3 * nw; ++k) total[k] += sums[t * (3 + 3 * nw) + k];
  T* react = reb->typed_data();
  for (int64_t k = 0; k < 3 * nw; ++k) react[k] = T(total[3 + k]);
  T* sc = scb->typed_data();
  sc[0] = T(total[0]), sc[1] = T(total[1]), sc[2] = T(total[2]);
  return ffi::Error::Success();
}

// The contact list (neighbors.ContactList's rebuild): every pair i < j closer than
// cut, sorted by (i, j), the rest of the capacity padded with n. Cells of at least
// cut on a grid over the particles' bounding box (a few per particle at most: a
// fragment far away makes cells larger, not more numerous), a counting sort into
// them, then the 27 neighbour cells of each particle. Non-finite positions take
// part in no pair. count: the pairs found (more than the capacity: overflow, the
// list holds the first ones).
template <ffi::DataType DT>
ffi::Error Pairs(ffi::ThreadPool pool, ffi::Buffer<DT> xb, ffi::Buffer<DT> cutb, ffi::ResultBuffer<ffi::S32> idxb,
                 ffi::ResultBuffer<ffi::S32> countb) {
  using T = ffi::NativeType<DT>;
  const int64_t n = xb.element_count() / 3;
  const int64_t cap = idxb->element_count() / 2;
  const T* __restrict x = xb.typed_data();
  const T cut = cutb.typed_data()[0], cut2 = cut * cut;
  int32_t* __restrict I = idxb->typed_data();
  int32_t* __restrict J = I + cap;
  double lo[3] = {1e300, 1e300, 1e300}, hi[3] = {-1e300, -1e300, -1e300};
  std::vector<uint8_t> ok(n);
  for (int64_t i = 0; i < n; ++i) {
    ok[i] = std::isfinite(x[3 * i]) && std::isfinite(x[3 * i + 1]) && std::isfinite(x[3 * i + 2]);
    if (ok[i])
      for (int k = 0; k < 3; ++k) lo[k] = std::min(lo[k], double(x[3 * i + k])), hi[k] = std::max(hi[k], double(x[3 * i + k]));
  }
  int64_t nc[3] = {1, 1, 1};
  double cs[3] = {1, 1, 1};
  for (int k = 0; k < 3; ++k) {
    const double ext = hi[k] > lo[k] ? hi[k] - lo[k] : 0.0;
    nc[k] = std::max<int64_t>(1, std::min<double>(std::floor(ext / double(cut)), 1 << 20));
  }
  const int64_t most = std::max<int64_t>(64, 4 * n);
  while (nc[0] * nc[1] * nc[2] > most) {   // halve the finest direction
    const int k = nc[0] >= nc[1] && nc[0] >= nc[2] ? 0 : (nc[1] >= nc[2] ? 1 : 2);
    nc[k] = (nc[k] + 1) / 2;
  }
  for (int k = 0; k < 3; ++k) cs[k] = hi[k] > lo[k] ? (hi[k] - lo[k]) / double(nc[k]) : 1.0;
  const int64_t ncell = nc[0] * nc[1] * nc[2];
  std::vector<int64_t> cell(n), start(ncell + 1, 0);
  std::vector<int32_t> order(n);
  for (int64_t i = 0; i < n; ++i) {
    if (!ok[i]) {
      cell[i] = -1;
      continue;
    }
    int64_t c[3];
    for (int k = 0; k < 3; ++k)
      c[k] = std::min<int64_t>(nc[k] - 1, std::max<int64_t>(0, int64_t((double(x[3 * i + k]) - lo[k]) / cs[k])));
    cell[i] = (c[2] * nc[1] + c[1]) * nc[0] + c[0];
    ++start[cell[i] + 1];
  }
  for (int64_t c = 0; c < ncell; ++c) start[c + 1] += start[c];
  {
    std::vector<int64_t> fill(start.begin(), start.end() - 1);
    for (int64_t i = 0; i < n; ++i)
      if (cell[i] >= 0) order[fill[cell[i]]++] = int32_t(i);
  }
  // the particles in parts of consecutive i, each listing its pairs in order; the
  // lists are copied one after the other into the result, which is therefore the
  // one-part list exactly
  const int parts = jaxdem::parts_for(4 * n);   // a particle's search: about 4 pairs' work
  std::vector<std::vector<int32_t>> found(parts);   // (i, j) of each part, in order
  jaxdem::parallel_for(pool, parts, [&](int t) {
    std::vector<int32_t>& out = found[t];
    std::vector<int32_t> js;
    for (int64_t i = n * t / parts; i < n * (t + 1) / parts; ++i) {
      if (cell[i] < 0) continue;
      const int64_t c0 = cell[i] % nc[0], c1 = (cell[i] / nc[0]) % nc[1], c2 = cell[i] / (nc[0] * nc[1]);
      js.clear();
      for (int64_t a = std::max<int64_t>(0, c2 - 1); a <= std::min(nc[2] - 1, c2 + 1); ++a)
        for (int64_t b = std::max<int64_t>(0, c1 - 1); b <= std::min(nc[1] - 1, c1 + 1); ++b)
          for (int64_t e = std::max<int64_t>(0, c0 - 1); e <= std::min(nc[0] - 1, c0 + 1); ++e) {
            const int64_t c = (a * nc[1] + b) * nc[0] + e;
            for (int64_t q = start[c]; q < start[c + 1]; ++q) {
              const int32_t j = order[q];
              if (j <= i) continue;
              const T dx = x[3 * i] - x[3 * j], dy = x[3 * i + 1] - x[3 * j + 1], dz = x[3 * i + 2] - x[3 * j + 2];
              if (dx * dx + dy * dy + dz * dz < cut2) js.push_back(j);
            }
          }
      std::sort(js.begin(), js.end());
      for (const int32_t j : js) out.push_back(int32_t(i)), out.push_back(j);
    }
  });
  std::vector<int64_t> first(parts + 1, 0);   // the list position of each part's first pair
  for (int t = 0; t < parts; ++t) first[t + 1] = first[t] + int64_t(found[t].size() / 2);
  const int64_t count = first[parts];
  jaxdem::parallel_for(pool, parts, [&](int t) {
    const int64_t s = std::min(first[t], cap), e = std::min(first[t + 1], cap);
    for (int64_t p = s; p < e; ++p) I[p] = found[t][2 * (p - first[t])], J[p] = found[t][2 * (p - first[t]) + 1];
  });
  for (int64_t p = std::min(count, cap); p < cap; ++p) I[p] = J[p] = int32_t(n);
  countb->typed_data()[0] = int32_t(std::min<int64_t>(count, INT32_MAX));
  return ffi::Error::Success();
}

// The bonds that broke in a step (before[k] and not after[k]): the first K of their
// indices in order, the rest of the K slots 0, and how many broke (more than K: the
// caller takes its path over all bonds). Words of 8 flags with no break are skipped
// with one test (PRED flags are bytes 0 or 1, so a & ~b is nonzero exactly there).
ffi::Error Gone(ffi::Buffer<ffi::PRED> beforeb, ffi::Buffer<ffi::PRED> afterb,
                ffi::ResultBuffer<ffi::S32> idxb, ffi::ResultBuffer<ffi::S32> countb) {
  const int64_t nb = beforeb.element_count(), room = idxb->element_count();
  const bool* __restrict a = beforeb.typed_data();
  const bool* __restrict b = afterb.typed_data();
  int32_t* __restrict idx = idxb->typed_data();
  int64_t c = 0, k = 0;
  for (; k + 8 <= nb; k += 8) {
    uint64_t wa, wb;
    std::memcpy(&wa, a + k, 8);
    std::memcpy(&wb, b + k, 8);
    if ((wa & ~wb) == 0) continue;
    for (int64_t q = k; q < k + 8; ++q)
      if (a[q] && !b[q]) {
        if (c < room) idx[c] = int32_t(q);
        ++c;
      }
  }
  for (; k < nb; ++k)
    if (a[k] && !b[k]) {
      if (c < room) idx[c] = int32_t(k);
      ++c;
    }
  for (int64_t q = std::min(c, room); q < room; ++q) idx[q] = 0;
  countb->typed_data()[0] = int32_t(std::min<int64_t>(c, INT32_MAX));
  return ffi::Error::Success();
}

}  // namespace

#define JAXDEM_CONTACTS(NAME, DT)                                                             \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                              \
      NAME, Contacts<DT>,                                                                     \
      ffi::Ffi::Bind() CTX_POOL ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT) \
          ARG_I.Arg<ffi::Buffer<ffi::PRED>>() RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT)          \
              .Attr<int64_t>("flags"));
#define JAXDEM_BONDS(NAME, DT)                                                                \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                              \
      NAME, Bonds<DT>,                                                                        \
      ffi::Ffi::Bind() CTX_POOL ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I ARG_I ARG_T(DT) ARG_T(DT) ARG_T(DT) \
          ARG_T(DT) .Arg<ffi::Buffer<ffi::PRED>>() ARG_T(DT) ARG_T(DT) ARG_T(DT) RET_T(DT)      \
              RET_T(DT) .Ret<ffi::Buffer<ffi::PRED>>() .Ret<ffi::Buffer<ffi::S32>>()             \
                  .Attr<int64_t>("flags"));
#define JAXDEM_WALLS(NAME, DT)                                                                \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(                                                              \
      NAME, Walls<DT>,                                                                        \
      ffi::Ffi::Bind() CTX_POOL ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_T(DT) ARG_I ARG_T(DT)       \
          ARG_T(DT) ARG_I RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT) RET_T(DT));

#define JAXDEM_PAIRS(NAME, DT)                                                                \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Pairs<DT>,                                              \
                                ffi::Ffi::Bind() CTX_POOL ARG_T(DT) ARG_T(DT) .Ret<ffi::Buffer<ffi::S32>>() \
                                    .Ret<ffi::Buffer<ffi::S32>>());
// no float argument: one kernel under both of the names the Python side looks up
#define JAXDEM_GONE(NAME)                                                                     \
  XLA_FFI_DEFINE_HANDLER_SYMBOL(NAME, Gone,                                                   \
                                ffi::Ffi::Bind().Arg<ffi::Buffer<ffi::PRED>>()                \
                                    .Arg<ffi::Buffer<ffi::PRED>>()                            \
                                    .Ret<ffi::Buffer<ffi::S32>>()                             \
                                    .Ret<ffi::Buffer<ffi::S32>>());

// the handlers of the library's precision and of the object's part (JAXDEM_PRECISION,
// JAXDEM_PART: bindings.h), in two halves of about equal compile time (float32: 5.0 and
// 4.9 s of g++ at -O3, against 3.8 and 7.3 s with the contacts alone in the first)
#if JAXDEM_F32 && JAXDEM_PART0
JAXDEM_CONTACTS(JaxdemContactsF32, ffi::F32)
JAXDEM_PAIRS(JaxdemPairsF32, ffi::F32)
JAXDEM_GONE(JaxdemGoneF32)
#endif
#if JAXDEM_F32 && JAXDEM_PART1
JAXDEM_BONDS(JaxdemBondsF32, ffi::F32)
JAXDEM_WALLS(JaxdemWallsF32, ffi::F32)
#endif
#if JAXDEM_F64 && JAXDEM_PART0
JAXDEM_CONTACTS(JaxdemContactsF64, ffi::F64)
JAXDEM_PAIRS(JaxdemPairsF64, ffi::F64)
JAXDEM_GONE(JaxdemGoneF64)
#endif
#if JAXDEM_F64 && JAXDEM_PART1
JAXDEM_BONDS(JaxdemBondsF64, ffi::F64)
JAXDEM_WALLS(JaxdemWallsF64, ffi::F64)
#endif
