// The "neon-dotprod" variant (aarch64 with the dot-product extension, e.g. Cortex-A55/A76 and
// later): isa_arm_neon.cpp compiled with -march=armv8.2-a+dotprod, its int8 path on SDOT
// (vdotq_s32) instead of widening multiplies.
#define MUT3R_NEON_DOTPROD 1
#include "isa_arm_neon.cpp"
