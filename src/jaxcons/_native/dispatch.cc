// The exported FFI handler: the plain tile kernel of the widest instruction set this CPU runs
// (plain.cc compiled once per set; see jaxcons/_native/build.py, which defines
// JAXCONS_HAVE_AVX2 / JAXCONS_HAVE_AVX512 for the variants the compiler built).

#include "xla/ffi/api/c_api.h"

extern "C" {
XLA_FFI_Error* jaxcons_plain_tile_generic(XLA_FFI_CallFrame* call_frame);
#if defined(JAXCONS_HAVE_AVX2)
XLA_FFI_Error* jaxcons_plain_tile_avx2(XLA_FFI_CallFrame* call_frame);
#endif
#if defined(JAXCONS_HAVE_AVX512)
XLA_FFI_Error* jaxcons_plain_tile_avx512(XLA_FFI_CallFrame* call_frame);
#endif
}

namespace {

using Handler = XLA_FFI_Error* (*)(XLA_FFI_CallFrame*);

#if defined(JAXCONS_HAVE_AVX2) || defined(JAXCONS_HAVE_AVX512)
// AVX2 and the x86-64-v3 features the compiler may emit beside it (FMA, BMI1/2)
bool cpu_v3() {
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
         __builtin_cpu_supports("bmi") && __builtin_cpu_supports("bmi2");
}
#endif

bool runs_avx2() {
#if defined(JAXCONS_HAVE_AVX2)
  return cpu_v3();
#else
  return false;
#endif
}

bool runs_avx512() {
#if defined(JAXCONS_HAVE_AVX512)
  return cpu_v3() && __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl") &&
         __builtin_cpu_supports("avx512cd");
#else
  return false;
#endif
}

Handler pick() {
#if defined(JAXCONS_HAVE_AVX512)
  if (runs_avx512()) return jaxcons_plain_tile_avx512;
#endif
#if defined(JAXCONS_HAVE_AVX2)
  if (runs_avx2()) return jaxcons_plain_tile_avx2;
#endif
  return jaxcons_plain_tile_generic;
}

const char* name_of(Handler h) {
#if defined(JAXCONS_HAVE_AVX512)
  if (h == jaxcons_plain_tile_avx512) return "avx512";
#endif
#if defined(JAXCONS_HAVE_AVX2)
  if (h == jaxcons_plain_tile_avx2) return "avx2";
#endif
  (void)h;
  return "generic";
}

const Handler chosen = pick();

}  // namespace

extern "C" {
__attribute__((visibility("default"))) XLA_FFI_Error* jaxcons_plain_tile(
    XLA_FFI_CallFrame* call_frame) {
  return chosen(call_frame);
}

// Whether this library has the variant `isa` and this CPU runs it.
__attribute__((visibility("default"))) int jaxcons_native_runs(const char* isa) {
  const char* names[3] = {"generic", "avx2", "avx512"};
  int which = -1;
  for (int i = 0; i < 3; ++i) {
    const char* a = names[i];
    const char* b = isa;
    while (*a && *a == *b) ++a, ++b;
    if (*a == 0 && *b == 0) which = i;
  }
  return which == 0 || (which == 1 && runs_avx2()) || (which == 2 && runs_avx512());
}

// The variants this library has, comma-separated ("generic,avx2,avx512" at most).
__attribute__((visibility("default"))) const char* jaxcons_native_compiled() {
  return "generic"
#if defined(JAXCONS_HAVE_AVX2)
         ",avx2"
#endif
#if defined(JAXCONS_HAVE_AVX512)
         ",avx512"
#endif
      ;
}

// The instruction set the kernel runs with ("avx512", "avx2" or "generic").
__attribute__((visibility("default"))) const char* jaxcons_native_isa() { return name_of(chosen); }
}

#ifndef JAXCONS_SOURCE_HASH
#define JAXCONS_SOURCE_HASH "unknown"
#endif
#ifndef JAXCONS_COMPILER
#define JAXCONS_COMPILER "unknown"
#endif

// The hash of the sources this library was built from (jaxcons/_native/build.py).
extern "C" __attribute__((visibility("default"))) const char* jaxcons_native_source_hash() {
  return JAXCONS_SOURCE_HASH;
}

// The compiler that built this library (the first line of its --version).
extern "C" __attribute__((visibility("default"))) const char* jaxcons_native_compiler() {
  return JAXCONS_COMPILER;
}
