/* The counter-based hash (lazyq_torch.hashing): the sponge h = mix32(h ^ c) per counter, over a
   broadcast 4-d grid. Round r takes the scalar scalars[r] (kinds[r] == 0) or the int64 tensor
   ptrs[r] with element strides strides[4 r .. 4 r + 3] (0 on broadcast axes). mode 0: int64
   hashes, 1: float32 uniforms (h >> 8) * 2^-24. */
#include "lazyq_simd.h"

/* The SIMD path compiled (lazyq_simd.h). */
LQ_DEFINE_SIMD_PATH

int64_t lq_counter_hash(uint32_t h0, int64_t n_rounds, const int64_t* kinds, const int64_t* scalars,
                        const int64_t* const* ptrs, const int64_t* strides, const int64_t* shape,
                        int64_t mode, void* out) {
    int64_t n = shape[0] * shape[1] * shape[2] * shape[3];
    uint32_t* state = (uint32_t*)malloc(sizeof(uint32_t) * (n > 0 ? n : 1));
    uint32_t* counter = (uint32_t*)malloc(sizeof(uint32_t) * (n > 0 ? n : 1));
    if (!state || !counter) { free(state); free(counter); return -1; }
    for (int64_t i = 0; i < n; i++) state[i] = h0;
    /* One round at a time over the whole grid: each loop is a plain vectorisable pass. */
    for (int64_t r = 0; r < n_rounds; r++) {
        if (!kinds[r]) {
            uint32_t c = (uint32_t)scalars[r];
            for (int64_t i = 0; i < n; i++) state[i] = mix32(state[i] ^ c);
            continue;
        }
        const int64_t* s = strides + 4 * r;
        const int64_t* p = ptrs[r];
        int64_t idx = 0;
        for (int64_t i0 = 0; i0 < shape[0]; i0++)
        for (int64_t i1 = 0; i1 < shape[1]; i1++)
        for (int64_t i2 = 0; i2 < shape[2]; i2++) {
            const int64_t* row = p + i0 * s[0] + i1 * s[1] + i2 * s[2];
            for (int64_t i3 = 0; i3 < shape[3]; i3++) counter[idx++] = (uint32_t)row[i3 * s[3]];
        }
        for (int64_t i = 0; i < n; i++) state[i] = mix32(state[i] ^ counter[i]);
    }
    if (mode) {
        float* uniform = (float*)out;
        for (int64_t i = 0; i < n; i++) uniform[i] = (float)(state[i] >> 8) * (1.0f / 16777216.0f);
    } else {
        int64_t* hash = (int64_t*)out;
        for (int64_t i = 0; i < n; i++) hash[i] = (int64_t)state[i];
    }
    free(state); free(counter);
    return 0;
}
