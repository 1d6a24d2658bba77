// Threads for the fused kernels of jaxdem (kernels.cc and any other source of
// jaxdem/native that includes this header).
//
// A kernel splits its work into parts, runs them on the calling thread and on XLA's
// intra-op thread pool (ffi::ThreadPool: the threads XLA runs its own ops on, created
// once by XLA, so there is no pool of ours, no thread start-up per call and no more
// busy threads than XLA would have), and combines the parts' results in part order.
// A result therefore depends on the number of parts and not on which thread ran which
// part, or when: deterministic for a given thread count, and equal to the one-part
// (single-thread) result to round-off (the sums are regrouped, not reordered at
// random).
//
// The number of parts is threads(), set from Python (jaxdem.native.set_threads; the
// environment variable JAXDEM_THREADS, default the CPUs the process may use), capped
// so that a part has at least kMinPart items of work: below that the wake-up of a
// pool thread (~10 us) costs more than the part saves.
//
// A pair pass (a list of pairs (i, j), sorted by i, that adds f to i and -f to j)
// is split by PairParts into contiguous runs of pairs, cut where i changes. Part t
// owns the rows [lo_t, lo_{t+1}) of each per-particle result (the i of its pairs) and
// adds to them directly; a row it touches outside them (a j beyond its rows) goes to
// its halo, a private block over the rows its pairs touch, which reduce() adds in
// after every part has finished, part by part in order. With the lists' spatial
// order the halos are a band of rows; an unsorted list is still summed right (its
// halos are then larger).
#pragma once

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <cstring>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace jaxdem {

// the number of parts a kernel may split its work into (jaxdem.native.set_threads)
inline std::atomic<int> g_threads{1};
inline int threads() { return std::max(1, g_threads.load(std::memory_order_relaxed)); }

// the least items of work (pairs, bonds, particles x boundaries) a part is given
constexpr int64_t kMinPart = 4096;

// parts for `work` items: at most threads(), each at least `least` items
inline int parts_for(int64_t work, int64_t least = kMinPart) {
  const int64_t p = work / std::max<int64_t>(1, least);
  return int(std::max<int64_t>(1, std::min<int64_t>(threads(), p)));
}

// f(t) for every part t in [0, parts), each exactly once. The caller runs parts too
// and waits only for parts a pool thread has already begun, so the call completes
// even where the pool runs nothing (a pool of size 1, or one busy with other ops);
// a pool task that starts after the last part was claimed finds none and returns
// without touching f. The caller spins briefly for the last parts, then sleeps until
// the thread that ends the last one wakes it: on a loaded machine a spinning caller
// would take the CPU from the very thread it waits for.
template <typename F>
void parallel_for(xla::ffi::ThreadPool& pool, int parts, F&& f) {
  if (parts <= 1) {
    if (parts == 1) f(0);
    return;
  }
  struct Job {
    std::atomic<int> next{0}, done{0};
    std::mutex m;
    std::condition_variable cv;
  };
  auto job = std::make_shared<Job>();
  auto* fn = &f;
  auto run = [job, fn, parts]() {
    for (int t = job->next.fetch_add(1, std::memory_order_relaxed); t < parts;
         t = job->next.fetch_add(1, std::memory_order_relaxed)) {
      (*fn)(t);
      if (job->done.fetch_add(1, std::memory_order_acq_rel) + 1 == parts) {
        std::lock_guard<std::mutex> lock(job->m);
        job->cv.notify_all();
      }
    }
  };
  const int64_t helpers = std::min<int64_t>(parts - 1, pool.num_threads());
  for (int64_t h = 0; h < helpers; ++h) pool.Schedule(decltype(run)(run));   // a copy each
  run();
  for (int spin = 0; spin < 4096; ++spin)
    if (job->done.load(std::memory_order_acquire) == parts) return;
  std::unique_lock<std::mutex> lock(job->m);
  job->cv.wait(lock, [&] { return job->done.load(std::memory_order_acquire) == parts; });
}

// The rows [hlo, hhi) the valid pairs (both indices < n) of [b0, b1) touch, or the
// empty range [n, 0) where there are none.
inline void touched_rows(const int32_t* I, const int32_t* J, int64_t b0, int64_t b1, int64_t n,
                         int64_t& hlo, int64_t& hhi) {
  int64_t a = n, z = -1;
  for (int64_t b = b0; b < b1; ++b) {
    const int64_t i = I[b], j = J[b];
    if (i >= n || j >= n || i < 0 || j < 0) continue;
    a = std::min(a, std::min(i, j)), z = std::max(z, std::max(i, j));
  }
  hlo = a, hhi = z + 1;
}

// The split of a pair list (I, J: m pairs, an index >= n marks an empty slot) into
// parts: part t takes the pairs [begin[t], begin[t + 1]) and owns the rows
// [lo[t], lo[t + 1]). Trailing empty slots (the padding of a contact list) are left
// to no part; the others are skipped by the kernels' own tests.
struct PairParts {
  int parts = 1;
  std::vector<int64_t> begin, lo;

  PairParts(const int32_t* I, const int32_t* J, int64_t m, int64_t n, int64_t least = kMinPart) {
    parts = parts_for(m, least);
    int64_t used = m;
    if (parts > 1) {
      while (used > 0 && (I[used - 1] >= n || J[used - 1] >= n)) --used;
      parts = parts_for(used, least);
    }
    if (parts == 1) used = m;   // one part: every slot, as a serial kernel
    begin.assign(parts + 1, used);
    lo.assign(parts + 1, n);
    begin[0] = 0, lo[0] = 0;
    for (int t = 1; t < parts; ++t) {
      int64_t b = std::max(begin[t - 1], used * t / parts);
      while (b > begin[t - 1] && b < used && I[b] == I[b - 1]) ++b;   // cut where i changes
      begin[t] = b;
      const int64_t row = b < used ? std::min<int64_t>(std::max<int64_t>(I[b], 0), n) : n;
      lo[t] = std::max(lo[t - 1], row);
    }
  }

  // part t's pairs [p0, p1), the rows it owns [lo, hi) and the rows its pairs touch
  // [hlo, hhi) (its own where it is the only part: it has no halo)
  struct Range {
    int64_t p0, p1, lo, hi, hlo, hhi;
  };
  Range range(int t, const int32_t* I, const int32_t* J, int64_t n) const {
    Range r{begin[t], begin[t + 1], lo[t], lo[t + 1], lo[t], lo[t + 1]};
    if (parts > 1) touched_rows(I, J, r.p0, r.p1, n, r.hlo, r.hhi);
    return r;
  }
};

// One per-particle result (n rows of w values) as part t of a pair pass adds to it:
// its own rows in place, the others in its halo (rows [hlo, hhi)).
template <typename T>
struct PartRows {
  T* out = nullptr;
  int64_t w = 0, lo = 0, hi = 0, hlo = 0, hhi = 0;
  std::unique_ptr<T[]> halo;

  // zero the own rows [lo, hi) of out and a halo over [hlo, hhi) (the rows the part
  // may touch; hlo <= lo, hi <= hhi), which is zeroed outside the own rows only
  void init(T* out_, int64_t w_, int64_t lo_, int64_t hi_, int64_t hlo_, int64_t hhi_) {
    out = out_, w = w_, lo = lo_, hi = hi_, hlo = std::min(hlo_, lo_), hhi = std::max(hhi_, hi_);
    if (!out) return;
    std::memset(out + w * lo, 0, sizeof(T) * w * (hi - lo));
    if (hlo < lo || hhi > hi) {
      halo.reset(new T[w * (hhi - hlo)]);   // not value-initialised: the own rows stay untouched
      std::memset(halo.get(), 0, sizeof(T) * w * (lo - hlo));
      std::memset(halo.get() + w * (hi - hlo), 0, sizeof(T) * w * (hhi - hi));
    }
  }
  // the same for part r of a pair pass (PairParts::range)
  void init(T* out_, int64_t w_, const PairParts::Range& r) { init(out_, w_, r.lo, r.hi, r.hlo, r.hhi); }
  inline T* row(int64_t p) { return p >= lo && p < hi ? out + w * p : halo.get() + w * (p - hlo); }

  // The same rows as a small value of W columns, to be held in a local of the loop (in
  // registers: a store through a row cannot make the loop reload it)
  template <int W>
  struct View {
    T* out;
    T* halo;
    int64_t lo, hi, hlo;
    inline T* row(int64_t p) const { return p >= lo && p < hi ? out + W * p : halo + W * (p - hlo); }
  };
  template <int W>
  View<W> view() const {
    return View<W>{out, halo.get(), lo, hi, hlo};
  }
  // the rows of a part that owns them all (a kernel on one part): no test
  template <int W>
  struct Whole {
    T* out;
    inline T* row(int64_t p) const { return out + W * p; }
  };
  template <int W>
  Whole<W> whole() const {
    return Whole<W>{out};
  }
};


// Adds the parts' halos into out (n rows of w), each row's in part order, the rows
// split into blocks over the pool.
template <typename T>
void reduce(xla::ffi::ThreadPool& pool, std::vector<PartRows<T>>& rows, int64_t n) {
  if (rows.empty() || !rows[0].out) return;
  const int64_t w = rows[0].w;
  int64_t extra = 0;
  for (const auto& r : rows) extra += (r.lo - r.hlo) + (r.hhi - r.hi);
  if (extra == 0) return;
  const int blocks = parts_for(extra * w);
  parallel_for(pool, blocks, [&](int k) {
    const int64_t a = n * k / blocks, z = n * (k + 1) / blocks;
    for (auto& r : rows) {
      T* out = r.out;
      const T* h = r.halo.get();
      for (const auto& [s, e] : {std::pair<int64_t, int64_t>{r.hlo, r.lo}, {r.hi, r.hhi}}) {
        const int64_t s1 = std::max(s, a), e1 = std::min(e, z);
        for (int64_t q = w * s1; q < w * e1; ++q) out[q] += h[q - w * r.hlo];
      }
    }
  });
}

}  // namespace jaxdem
