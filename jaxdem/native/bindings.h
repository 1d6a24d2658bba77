// What every source of jaxdem/native shares beside its laws (law.h) and threads
// (parallel.h): the float types and the two objects a source is built as, the
// thread count's entry points for Python, and the shorthands of the FFI bindings.
#pragma once

#include <cstdint>

#include "parallel.h"
#include "xla/ffi/api/ffi.h"

// The float types a library defines its handlers for: jaxdem.native builds each source
// once per precision a run uses (-DJAXDEM_PRECISION=32 or 64), which compiles half the
// code of both; left undefined (a build by hand), both.
#ifndef JAXDEM_PRECISION
#define JAXDEM_F32 1
#define JAXDEM_F64 1
#else
#define JAXDEM_F32 (JAXDEM_PRECISION == 32)
#define JAXDEM_F64 (JAXDEM_PRECISION == 64)
#endif
// The part of a source's handlers an object defines: jaxdem.native compiles a source
// as two objects at once (-DJAXDEM_PART=0 and 1, each with about half of the code to
// optimise) and links them into the one library; left undefined, every handler.
#ifndef JAXDEM_PART
#define JAXDEM_PART0 1
#define JAXDEM_PART1 1
#else
#define JAXDEM_PART0 (JAXDEM_PART == 0)
#define JAXDEM_PART1 (JAXDEM_PART == 1)
#endif

#if JAXDEM_PART1   // (once in a library)
// The number of parts the kernels of a library split their work into
// (jaxdem.native.set_threads sets every loaded library's count), and the parts of a
// kernel's `work` items (pairs, bonds, particles x boundaries / 8, 4 x particles of
// the list build) at the present count.
extern "C" void JaxdemSetThreads(int32_t threads) { jaxdem::g_threads.store(threads < 1 ? 1 : threads); }
extern "C" int32_t JaxdemThreads() { return jaxdem::threads(); }
extern "C" int32_t JaxdemPartsFor(int64_t work) { return jaxdem::parts_for(work); }
#endif

// FFI bindings: the argument and result buffers of each kernel, in order (the kernels
// that split their work first take XLA's intra-op thread pool)
#define CTX_POOL .Ctx<xla::ffi::ThreadPool>()
#define ARG_T(DT) .Arg<xla::ffi::Buffer<DT>>()
#define ARG_I .Arg<xla::ffi::Buffer<xla::ffi::S32>>()
#define RET_T(DT) .Ret<xla::ffi::Buffer<DT>>()
