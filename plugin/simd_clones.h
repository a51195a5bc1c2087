/* LMPBUNDLE_SIMD_CLONES: compile a hot loop for AVX-512, AVX2 and the baseline x86-64, the
   clone chosen at load time (GCC target_clones; elsewhere a plain function). With
   -ffp-contract=off (CMakeLists.txt) the clones give bit-identical results. */
#ifndef LMPBUNDLE_SIMD_CLONES_H
#define LMPBUNDLE_SIMD_CLONES_H

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
#define LMPBUNDLE_SIMD_CLONES __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define LMPBUNDLE_SIMD_CLONES
#endif

#endif
