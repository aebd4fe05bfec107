"""Small compiled CPU kernels, built at first use with the system C compiler (DESIGN §8).

It lives in the matchers package, which stands alone (it imports nothing from the simulator);
the simulator imports it for its two kernels (hash and sensing rings).

Two hot spots have no fast enough torch expression on CPU:

* exact L1 k-nearest-neighbours, where the cost is the *selection*, not the arithmetic
  (``torch.topk`` on a (B, N) matrix costs more than computing it): the kernel computes the
  distances block by block and keeps a running top-width per query in a small heap, so the
  (B, N) matrix never exists;
* the counter-based hash of the simulator (:mod:`lazyq_torch.sim.rng`), ~50 tiny integer
  tensor ops per draw in torch, one pass here.

The C source below is compiled once per machine with ``cc -O3 -march=native`` into a cache
directory (``$LAZYQ_KERNEL_CACHE``, else ``~/.cache/lazyq_torch``, else a temporary
directory) and loaded with :mod:`ctypes`, which releases the GIL during a call, so large calls
are split over ``torch.get_num_threads()`` Python threads. Nothing is built at import time.

Where no compiler works, or with ``LAZYQ_KERNELS=0`` in the environment, or after
:func:`set_enabled(False) <set_enabled>`, :func:`library` returns None and every caller uses its
torch path. The arithmetic is IEEE float32 in a fixed order (see
:mod:`lazyq_torch.matchers.kernels`), with or without AVX-512, so results are the same
bit for bit on every machine that builds it.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Optional

import torch

VECTOR_OPS = r"""
#if defined(__AVX512F__)
typedef __m512 vec;
#define VZERO() _mm512_setzero_ps()
#define VLOAD(p) _mm512_loadu_ps(p)
#define VSET1(x) _mm512_set1_ps(x)
#define VABSDIFF(a, b) _mm512_abs_ps(_mm512_sub_ps((a), (b)))
#define VADD(a, b) _mm512_add_ps((a), (b))
typedef __mmask16 lanemask;
#define VLESS(valid, a, x) _mm512_mask_cmp_ps_mask((valid), (a), _mm512_set1_ps(x), _CMP_LT_OQ)
#define VSTORE(p, a) _mm512_storeu_ps((p), (a))
#else
typedef struct { float v[LANES]; } vec;
static inline vec VZERO(void) { vec r; for (int l = 0; l < LANES; l++) r.v[l] = 0.0f; return r; }
static inline vec VLOAD(const float* p) { vec r; memcpy(r.v, p, sizeof r.v); return r; }
static inline vec VSET1(float x) { vec r; for (int l = 0; l < LANES; l++) r.v[l] = x; return r; }
static inline vec VABSDIFF(vec a, vec b) {
    vec r; for (int l = 0; l < LANES; l++) r.v[l] = fabsf(a.v[l] - b.v[l]); return r;
}
static inline vec VADD(vec a, vec b) { vec r; for (int l = 0; l < LANES; l++) r.v[l] = a.v[l] + b.v[l]; return r; }
typedef uint32_t lanemask;
static inline lanemask VLESS(lanemask valid, vec a, float x) {
    lanemask m = 0; for (int l = 0; l < LANES; l++) if (a.v[l] < x) m |= 1u << l; return m & valid;
}
static inline void VSTORE(float* p, vec a) { memcpy(p, a.v, sizeof a.v); }
#endif
"""
"""The vector type of the kernels and its operations: one AVX-512 register of 16 float32 lanes, or
a plain array the compiler may vectorize (needs ``LANES``, <immintrin.h>, <string.h>, <math.h>).
Shared with :mod:`lazyq_torch.matchers.kernel_ivf`."""

SOURCE = r"""
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <math.h>
#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#define LANES 16
#define NO_INDEX INT64_MAX
/* Keys of one tile stay in L2 while every query group of a thread scans them. */
#define TILE_BYTES (192 * 1024)

int64_t lq_version(void) { return 9; }
int64_t lq_has_avx512(void) {
#if defined(__AVX512F__)
    return 1;
#else
    return 0;
#endif
}

/* ------------------------------------------------------------------ top-w heaps
   One max-heap of w (distance, index) entries per query, ordered lexicographically, so that
   among equal distances the lowest indices are kept (keys are scanned in increasing index
   order; a new key only enters when strictly nearer than the root). */
static inline int entry_gt(float da, int64_t ia, float db, int64_t ib) {
    return da > db || (da == db && ia > ib);
}

static void heap_init(float* hd, int64_t* hi, int64_t w) {
    for (int64_t j = 0; j < w; j++) { hd[j] = INFINITY; hi[j] = NO_INDEX; }
}

static inline void heap_sift_down(float* hd, int64_t* hi, int64_t size, int64_t pos, float d, int64_t i) {
    for (;;) {
        int64_t child = 2 * pos + 1;
        if (child >= size) break;
        if (child + 1 < size && entry_gt(hd[child + 1], hi[child + 1], hd[child], hi[child])) child++;
        if (!entry_gt(hd[child], hi[child], d, i)) break;
        hd[pos] = hd[child]; hi[pos] = hi[child];
        pos = child;
    }
    hd[pos] = d; hi[pos] = i;
}

/* Heap -> ascending (distance, index) rows, padding index -1. */
static void heap_finish(float* hd, int64_t* hi, int64_t w) {
    for (int64_t size = w - 1; size > 0; size--) {
        float d = hd[size]; int64_t i = hi[size];
        hd[size] = hd[0]; hi[size] = hi[0];
        heap_sift_down(hd, hi, size, 0, d, i);
    }
    for (int64_t j = 0; j < w; j++) if (hi[j] == NO_INDEX) hi[j] = -1;
}

static inline void heap_offer(float* hd, int64_t* hi, int64_t w, float d, int64_t i) {
    if (d < hd[0]) heap_sift_down(hd, hi, w, 0, d, i);
}

/* ------------------------------------------------------------------ sorted lists (w <= 16)
   For small widths, a list of 16 (distance, index) pairs kept sorted by (distance, index), in
   one vector each: a new pair (always the largest index so far) goes after every entry of equal
   distance; inserting is branch-free. Pairs past w are kept too and simply never returned. */
#define SL 16
static void sl_init(float* ld, int32_t* li) {
    for (int j = 0; j < SL; j++) { ld[j] = INFINITY; li[j] = -1; }
}

#if defined(__AVX512F__)
static inline float sl_offer(float* ld, int32_t* li, int64_t w, float v, int32_t index) {
    if (!(v < ld[w - 1])) return ld[w - 1];
    const __m512i up = _mm512_set_epi32(14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0, 0);
    __m512 best = _mm512_loadu_ps(ld);
    __m512i best_index = _mm512_loadu_si512((const void*)li);
    __m512 value = _mm512_set1_ps(v);
    __mmask16 after = _mm512_cmp_ps_mask(best, value, _CMP_GT_OQ); /* a suffix of the lanes */
    __mmask16 slot = after & (__mmask16)~(after << 1);
    best = _mm512_mask_blend_ps(after, best, _mm512_permutexvar_ps(up, best));
    best_index = _mm512_mask_blend_epi32(after, best_index, _mm512_permutexvar_epi32(up, best_index));
    best = _mm512_mask_blend_ps(slot, best, value);
    best_index = _mm512_mask_blend_epi32(slot, best_index, _mm512_set1_epi32(index));
    _mm512_storeu_ps(ld, best);
    _mm512_storeu_si512((void*)li, best_index);
    return ld[w - 1];
}
#else
static inline float sl_offer(float* ld, int32_t* li, int64_t w, float v, int32_t index) {
    if (!(v < ld[w - 1])) return ld[w - 1];
    int j = SL - 1;
    while (j > 0 && ld[j - 1] > v) { ld[j] = ld[j - 1]; li[j] = li[j - 1]; j--; }
    ld[j] = v; li[j] = index;
    return ld[w - 1];
}
#endif

static void sl_finish(const float* ld, const int32_t* li, int64_t w, float* out_d, int64_t* out_i) {
    for (int64_t j = 0; j < w; j++) { out_d[j] = ld[j]; out_i[j] = li[j]; }
}

/* Per-slot top-w state: sorted lists for w <= 16, heaps written in place otherwise. */
typedef struct {
    int64_t w;
    float* ld; int32_t* li;      /* sorted lists, SL per slot (w <= 16) */
    float* hd; int64_t* hi;      /* heaps, w per slot (w > 16): the output arrays */
} topw;

static int topw_init(topw* t, int64_t slots, int64_t w, float* out_d, int64_t* out_i) {
    t->w = w; t->hd = out_d; t->hi = out_i; t->ld = NULL; t->li = NULL;
    if (w <= SL) {
        t->ld = (float*)malloc(sizeof(float) * SL * (slots > 0 ? slots : 1));
        t->li = (int32_t*)malloc(sizeof(int32_t) * SL * (slots > 0 ? slots : 1));
        if (!t->ld || !t->li) { free(t->ld); free(t->li); return -1; }
        for (int64_t s = 0; s < slots; s++) sl_init(t->ld + s * SL, t->li + s * SL);
    } else {
        for (int64_t s = 0; s < slots; s++) heap_init(out_d + s * w, out_i + s * w, w);
    }
    return 0;
}

/* Offer (v, index) to slot s; returns the slot's new admission bound. */
static inline float topw_offer(const topw* t, int64_t s, float v, int64_t index) {
    if (t->ld) return sl_offer(t->ld + s * SL, t->li + s * SL, t->w, v, (int32_t)index);
    heap_offer(t->hd + s * t->w, t->hi + s * t->w, t->w, v, index);
    return t->hd[s * t->w];
}

static void topw_finish(topw* t, int64_t slots) {
    for (int64_t s = 0; s < slots; s++) {
        if (t->ld) sl_finish(t->ld + s * SL, t->li + s * SL, t->w, t->hd + s * t->w, t->hi + s * t->w);
        else heap_finish(t->hd + s * t->w, t->hi + s * t->w, t->w);
    }
    free(t->ld); free(t->li);
}

static int64_t tile_blocks(int64_t row_floats) {
    int64_t t = TILE_BYTES / (row_floats * LANES * 4);
    return t < 1 ? 1 : t;
}

/* ------------------------------------------------------------------ L1 distances
   Keys are packed in blocks of 16: P[b][j][l] = key (16 b + l), component j. The distance of a
   query to a key is  acc = 0; for j in 0..D-1: acc = acc + |q_j - k_j|  in float32, in that
   order, for every key: bit-equal keys give bit-equal distances. */""" + VECTOR_OPS + r"""
static inline lanemask valid_lanes(int64_t base, int64_t n) {
    int64_t left = n - base;
    return left >= LANES ? (lanemask)0xFFFF : (lanemask)((1u << left) - 1u);
}

/* acc[g] = distances of queries q + g D (g < G) to the 16 keys of block kb. */
static inline __attribute__((always_inline)) void block_l1(const float* q, int64_t D, const float* kb, int G,
                                                           vec* acc) {
    for (int g = 0; g < G; g++) acc[g] = VZERO();
    for (int64_t j = 0; j < D; j++) {
        vec kv = VLOAD(kb + j * LANES);
#pragma GCC unroll 8
        for (int g = 0; g < G; g++) acc[g] = VADD(acc[g], VABSDIFF(VSET1(q[g * D + j]), kv));
    }
}

/* block_l1 over the components in dims only (a bit set, ascending): exact whenever every
   component left out is +-0 in all G queries and in all 16 keys (its terms |0 - 0| = +0 would
   leave acc unchanged). */
static inline __attribute__((always_inline)) void block_l1_dims(const float* q, int64_t D, const float* kb, int G,
                                                                uint64_t dims, vec* acc) {
    for (int g = 0; g < G; g++) acc[g] = VZERO();
    while (dims) {
        int64_t j = __builtin_ctzll(dims);
        dims &= dims - 1;
        vec kv = VLOAD(kb + j * LANES);
#pragma GCC unroll 8
        for (int g = 0; g < G; g++) acc[g] = VADD(acc[g], VABSDIFF(VSET1(q[g * D + j]), kv));
    }
}

/* Bit j set when component j of some key of block b is nonzero (D <= 64): cols[b] (a memory's
   constant: LazyKernel computes it once). */
int64_t lq_block_columns(const float* P, int64_t D, int64_t nblocks, uint64_t* cols) {
    for (int64_t b = 0; b < nblocks; b++) {
        const float* kb = P + b * D * LANES;
        uint64_t m = 0;
        for (int64_t j = 0; j < D; j++) {
            int any = 0;
            for (int l = 0; l < LANES; l++) any |= kb[j * LANES + l] != 0.0f;
            m |= (uint64_t)any << j;
        }
        cols[b] = m;
    }
    return 0;
}

/* Bit j set when component j of some of the G queries q (G, D) is nonzero (D <= 64). */
static inline uint64_t query_columns(const float* q, int64_t D, int G) {
    uint64_t m = 0;
    for (int g = 0; g < G; g++)
        for (int64_t j = 0; j < D; j++) m |= (uint64_t)(q[g * D + j] != 0.0f) << j;
    return m;
}

static inline __attribute__((always_inline)) void topk_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1,
    const topw* t, int64_t s0, float* worst)
{
    vec acc[8];
    float tmp[LANES];
    for (int64_t b = b0; b < b1; b++) {
        block_l1(q, D, P + b * D * LANES, G, acc);
        int64_t base = b * LANES;
        lanemask valid = valid_lanes(base, n);
        for (int g = 0; g < G; g++) {
            lanemask m = VLESS(valid, acc[g], worst[g]);
            if (!m) continue;
            VSTORE(tmp, acc[g]);
            float bound = worst[g];
            do {
                int l = __builtin_ctz((unsigned)m);
                m &= m - 1;
                if (tmp[l] < bound) bound = topw_offer(t, s0 + g, tmp[l], base + l);
            } while (m);
            worst[g] = bound;
        }
    }
}

/* Exact top-w by (distance, index) of queries Q (nq, D) over key blocks [b0, b1) of P (n keys).
   out_d, out_i: (nq, w) ascending, padded with (+inf, -1). */
int64_t lq_l1_topk(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n,
                   int64_t b0, int64_t b1, int64_t w, float* out_d, int64_t* out_i) {
    topw t;
    float* worst = (float*)malloc(sizeof(float) * (nq > 0 ? nq : 1));
    if (!worst || topw_init(&t, nq, w, out_d, out_i)) { free(worst); return -1; }
    for (int64_t r = 0; r < nq; r++) worst[r] = INFINITY;
    int64_t tile = tile_blocks(D);
    for (int64_t t0 = b0; t0 < b1; t0 += tile) {
        int64_t t1 = t0 + tile < b1 ? t0 + tile : b1;
        int64_t r = 0;
        for (; r + 8 <= nq; r += 8) topk_scan(8, Q + r * D, D, P, n, t0, t1, &t, r, worst + r);
        for (; r + 4 <= nq; r += 4) topk_scan(4, Q + r * D, D, P, n, t0, t1, &t, r, worst + r);
        for (; r < nq; r++) topk_scan(1, Q + r * D, D, P, n, t0, t1, &t, r, worst + r);
    }
    topw_finish(&t, nq);
    free(worst);
    return 0;
}

static inline __attribute__((always_inline)) void dense_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1, float* out)
{
    vec acc[8];
    float tmp[LANES];
    for (int64_t b = b0; b < b1; b++) {
        block_l1(q, D, P + b * D * LANES, G, acc);
        int64_t base = b * LANES, count = n - base < LANES ? n - base : LANES;
        for (int g = 0; g < G; g++) {
            if (count == LANES) { VSTORE(out + g * n + base, acc[g]); continue; }
            VSTORE(tmp, acc[g]);
            memcpy(out + g * n + base, tmp, sizeof(float) * count);
        }
    }
}

/* dense_scan skipping the components that are zero in the G queries and in a whole block
   (cols: lq_block_columns): the same values bit for bit, in a fraction of the time on sparse
   situations. */
static inline __attribute__((always_inline)) void sparse_scan(
    int G, const float* q, int64_t D, const float* P, int64_t n, int64_t b0, int64_t b1, const uint64_t* cols,
    float* out)
{
    vec acc[8];
    float tmp[LANES];
    uint64_t qcols = query_columns(q, D, G);
    for (int64_t b = b0; b < b1; b++) {
        block_l1_dims(q, D, P + b * D * LANES, G, qcols | cols[b], acc);
        int64_t base = b * LANES, count = n - base < LANES ? n - base : LANES;
        for (int g = 0; g < G; g++) {
            if (count == LANES) { VSTORE(out + g * n + base, acc[g]); continue; }
            VSTORE(tmp, acc[g]);
            memcpy(out + g * n + base, tmp, sizeof(float) * count);
        }
    }
}

/* Every distance: out (nq, n). */
int64_t lq_l1_dense(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, float* out) {
    int64_t nblocks = (n + LANES - 1) / LANES, tile = tile_blocks(D);
    for (int64_t t0 = 0; t0 < nblocks; t0 += tile) {
        int64_t t1 = t0 + tile < nblocks ? t0 + tile : nblocks;
        int64_t r = 0;
        for (; r + 8 <= nq; r += 8) dense_scan(8, Q + r * D, D, P, n, t0, t1, out + r * n);
        for (; r < nq; r++) dense_scan(1, Q + r * D, D, P, n, t0, t1, out + r * n);
    }
    return 0;
}

/* ------------------------------------------------------------------ wide selections
   For widths that are a large share of N (re-searches of big tie sets): each row's distances
   are computed densely (in index order) and sorted by a stable LSD radix sort on their bit
   patterns (distances are >= +0, so the bits sort like the values): the canonical
   (distance, index) order, whatever the number of equal distances. */
static int64_t radix_sort(uint32_t* keys, int32_t* index, uint32_t* keys2, int32_t* index2, int64_t n) {
    /* Returns 0 if the result is in (keys, index), 1 if in (keys2, index2). */
    int64_t count[256];
    int where = 0;
    for (int shift = 0; shift < 32; shift += 8) {
        uint32_t* src_k = where ? keys2 : keys; int32_t* src_i = where ? index2 : index;
        uint32_t* dst_k = where ? keys : keys2; int32_t* dst_i = where ? index : index2;
        memset(count, 0, sizeof count);
        for (int64_t i = 0; i < n; i++) count[(src_k[i] >> shift) & 255u]++;
        int skip = 0;
        for (int b = 0; b < 256; b++) if (count[b] == n) { skip = 1; break; }
        if (skip) continue;  /* every key has this byte: the pass would not move anything */
        int64_t total = 0;
        for (int b = 0; b < 256; b++) { int64_t c = count[b]; count[b] = total; total += c; }
        for (int64_t i = 0; i < n; i++) {
            int64_t pos = count[(src_k[i] >> shift) & 255u]++;
            dst_k[pos] = src_k[i]; dst_i[pos] = src_i[i];
        }
        where ^= 1;
    }
    return where;
}

int64_t lq_l1_select(const float* Q, int64_t nq, int64_t D, const float* P, int64_t n, int64_t w,
                     float* out_d, int64_t* out_i) {
    int64_t nblocks = (n + LANES - 1) / LANES, keep = w < n ? w : n, m = n > 0 ? n : 1;
    float* rows = (float*)malloc(sizeof(float) * 8 * m);
    uint32_t* keys = (uint32_t*)malloc(sizeof(uint32_t) * 2 * m);
    int32_t* index = (int32_t*)malloc(sizeof(int32_t) * 2 * m);
    if (!rows || !keys || !index) { free(rows); free(keys); free(index); return -1; }
    for (int64_t r0 = 0; r0 < nq; r0 += 8) {
        int64_t g_count = nq - r0 < 8 ? nq - r0 : 8;
        if (g_count == 8) dense_scan(8, Q + r0 * D, D, P, n, 0, nblocks, rows);
        else for (int64_t g = 0; g < g_count; g++) dense_scan(1, Q + (r0 + g) * D, D, P, n, 0, nblocks, rows + g * n);
        for (int64_t g = 0; g < g_count; g++) {
            memcpy(keys, rows + g * n, sizeof(uint32_t) * n);
            for (int64_t i = 0; i < n; i++) index[i] = (int32_t)i;
            int64_t where = radix_sort(keys, index, keys + m, index + m, n);
            const uint32_t* sorted_k = keys + where * m; const int32_t* sorted_i = index + where * m;
            float* d = out_d + (r0 + g) * w; int64_t* ix = out_i + (r0 + g) * w;
            memcpy(d, sorted_k, sizeof(float) * keep);
            for (int64_t j = 0; j < keep; j++) ix[j] = sorted_i[j];
            for (int64_t j = keep; j < w; j++) { d[j] = INFINITY; ix[j] = -1; }
        }
    }
    free(rows); free(keys); free(index);
    return 0;
}

/* ------------------------------------------------------------------ duplicate rows
   Identical queries have identical raw results: search each distinct row once. inverse[i] =
   the distinct row of row i, in order of first occurrence; returns the number of distinct rows
   (first[j] = the first row of distinct row j). Rows are compared bit for bit. */
static inline uint64_t row_hash(const uint32_t* row, int64_t d) {
    uint64_t h = 0x9E3779B97F4A7C15ull;
    for (int64_t j = 0; j < d; j++) { h ^= row[j]; h *= 0xBF58476D1CE4E5B9ull; h ^= h >> 29; }
    return h;
}

int64_t lq_unique_rows(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first) {
    int64_t size = 16;
    while (size < 2 * n) size <<= 1;
    int64_t* table = (int64_t*)malloc(sizeof(int64_t) * size);
    if (!table) return -1;
    for (int64_t s = 0; s < size; s++) table[s] = -1;
    const uint32_t* bits = (const uint32_t*)X;
    int64_t n_unique = 0;
    for (int64_t i = 0; i < n; i++) {
        const uint32_t* row = bits + i * d;
        int64_t slot = (int64_t)(row_hash(row, d) & (uint64_t)(size - 1));
        for (;;) {
            int64_t u = table[slot];
            if (u < 0) { table[slot] = n_unique; first[n_unique] = i; inverse[i] = n_unique++; break; }
            if (memcmp(bits + first[u] * d, row, sizeof(uint32_t) * d) == 0) { inverse[i] = u; break; }
            slot = (slot + 1) & (size - 1);
        }
    }
    free(table);
    return n_unique;
}

/* torch.unique(rows, dim=0, return_inverse=True) on CPU compares rows one tensor op at a time:
   this gives the same result (distinct rows sorted lexicographically by value, -0 == +0, and
   the inverse map) by hashing, then a merge sort of the distinct rows only. */
static inline int row_cmp(const float* a, const float* b, int64_t d) {
    for (int64_t j = 0; j < d; j++) {
        if (a[j] < b[j]) return -1;
        if (a[j] > b[j]) return 1;
    }
    return 0;
}

static inline uint64_t value_hash(const float* row, int64_t d) {
    uint64_t h = 0x9E3779B97F4A7C15ull;
    for (int64_t j = 0; j < d; j++) {
        uint32_t bits; float v = row[j] + 0.0f;  /* -0 + 0 = +0: equal values, equal bits */
        memcpy(&bits, &v, 4);
        h ^= bits; h *= 0xBF58476D1CE4E5B9ull; h ^= h >> 29;
    }
    return h;
}

int64_t lq_unique_rows_sorted(const float* X, int64_t n, int64_t d, int64_t* inverse, int64_t* first) {
    int64_t size = 16;
    while (size < 2 * n) size <<= 1;
    int64_t* table = (int64_t*)malloc(sizeof(int64_t) * size);
    int64_t* order = (int64_t*)malloc(sizeof(int64_t) * (n > 0 ? n : 1));
    int64_t* spare = (int64_t*)malloc(sizeof(int64_t) * (n > 0 ? n : 1));
    if (!table || !order || !spare) { free(table); free(order); free(spare); return -1; }
    for (int64_t s = 0; s < size; s++) table[s] = -1;
    int64_t n_unique = 0;
    for (int64_t i = 0; i < n; i++) {
        const float* row = X + i * d;
        int64_t slot = (int64_t)(value_hash(row, d) & (uint64_t)(size - 1));
        for (;;) {
            int64_t u = table[slot];
            if (u < 0) { table[slot] = n_unique; first[n_unique] = i; inverse[i] = n_unique++; break; }
            if (row_cmp(X + first[u] * d, row, d) == 0) { inverse[i] = u; break; }
            slot = (slot + 1) & (size - 1);
        }
    }
    /* bottom-up merge sort of the distinct ids by their rows */
    for (int64_t u = 0; u < n_unique; u++) order[u] = u;
    for (int64_t width = 1; width < n_unique; width *= 2) {
        for (int64_t lo = 0; lo < n_unique; lo += 2 * width) {
            int64_t mid = lo + width < n_unique ? lo + width : n_unique;
            int64_t hi = lo + 2 * width < n_unique ? lo + 2 * width : n_unique;
            int64_t a = lo, b = mid, o = lo;
            while (a < mid && b < hi)
                spare[o++] = row_cmp(X + first[order[b]] * d, X + first[order[a]] * d, d) < 0 ? order[b++] : order[a++];
            while (a < mid) spare[o++] = order[a++];
            while (b < hi) spare[o++] = order[b++];
        }
        int64_t* t = order; order = spare; spare = t;
    }
    /* rank of each distinct id; first[] in sorted order */
    for (int64_t r = 0; r < n_unique; r++) { table[order[r]] = r; spare[r] = first[order[r]]; }
    for (int64_t r = 0; r < n_unique; r++) first[r] = spare[r];
    for (int64_t i = 0; i < n; i++) inverse[i] = table[inverse[i]];
    free(table); free(order); free(spare);
    return n_unique;
}

/* ------------------------------------------------------------------ CMOMMT sensing
   The sensing rings of lazyq_torch.sim.CMOMMT._sense_torch, op for op in float32: offsets by
   subtraction, distance sqrt(fma(dy, dy, dx * dx)) (torch's vector_norm over a last axis of 2),
   bearing atan2f (torch's scalar atan2 on strided views is the C library's), Python-style
   remainder (exact fmod), sector floor(bearing * (S / 2 pi)) clamped, proximity 1 - d / range,
   max per sector. tests/test_fast_paths.py checks it against torch bit for bit. */
static inline float py_remainder(float a, float b) {
    /* Python's a % b for b > 0 as torch.remainder computes it: fmodf, exact, taken directly
       when |a| < 2b (Sterbenz: |a| - b is exact for b <= |a| < 2b). */
    float m, aa = fabsf(a);
    if (aa < b) m = a;
    else if (aa < 2.0f * b) m = a - copysignf(b, a);
    else m = fmodf(a, b);
    if (m != 0.0f && ((b < 0.0f) != (m < 0.0f))) m += b;
    return m;
}

static inline int64_t sector_of(float bearing_world, float heading, int64_t S, float two_pi, float scale) {
    float bearing = py_remainder(bearing_world - heading, two_pi);
    int64_t sector = (int64_t)floorf(bearing * scale);
    return sector < 0 ? 0 : (sector > S - 1 ? S - 1 : sector);
}

/* atan2(y, x) within 1.3e-5 (Abramowitz & Stegun 4.4.49 on [0, 1], float evaluation), for
   max(|x|, |y|) >= 1e-30. */
static inline float atan2_near(float y, float x) {
    float ax = fabsf(x), ay = fabsf(y);
    float z = (ax < ay ? ax : ay) / (ax < ay ? ay : ax), s = z * z;
    float p = ((((0.0208351f * s - 0.0851330f) * s + 0.1801410f) * s - 0.3302995f) * s + 0.9998660f) * z;
    if (ay > ax) p = 1.57079633f - p;
    if (x < 0.0f) p = 3.14159265f - p;
    return y < 0.0f ? -p : p;
}

/* The sector of floor(((atan2f(dy, dx) - heading) mod 2 pi) * scale), clamped, exactly: from an
   approximate angle when both ends of its error interval give the same sector (the map from
   the angle to the sector is monotone between wraps), else from atan2f itself. */
static inline int64_t bearing_sector(float dx, float dy, float heading, int64_t S, float two_pi, float scale) {
    const float margin = 1e-4f;  /* > 7x the approximation's error plus atan2f's */
    if (fabsf(dx) + fabsf(dy) >= 1e-30f) {
        float near = atan2_near(dy, dx);
        int64_t lo = sector_of(near - margin, heading, S, two_pi, scale);
        if (lo == sector_of(near + margin, heading, S, two_pi, scale)) return lo;
    }
    return sector_of(atan2f(dy, dx), heading, S, two_pi, scale);
}

static inline void ring_put(float* ring, float dx, float dy, float d, float heading, float range, int64_t S,
                            float two_pi, float scale) {
    int64_t sector = bearing_sector(dx, dy, heading, S, two_pi, scale);
    float proximity = 1.0f - d / range;
    if (proximity > ring[sector]) ring[sector] = proximity;
}

#if defined(__AVX512F__)
/* sector_of for 16 angles; lanes whose remainder would need fmodf are added to *slow. */
static inline __m512i sector_lanes(__m512 angle, __m512 heading, int64_t S, float two_pi, float scale,
                                   __mmask16* slow) {
    const __m512 b = _mm512_set1_ps(two_pi), sign = _mm512_set1_ps(-0.0f);
    __m512 a = _mm512_sub_ps(angle, heading);
    __m512 aa = _mm512_abs_ps(a);
    *slow |= _mm512_cmp_ps_mask(aa, _mm512_set1_ps(2.0f * two_pi), _CMP_GE_OQ);
    __mmask16 wide = _mm512_cmp_ps_mask(aa, b, _CMP_GE_OQ);
    __m512 m = _mm512_mask_sub_ps(a, wide, a, _mm512_or_ps(_mm512_and_ps(a, sign), b));  /* a - copysign(b, a) */
    m = _mm512_mask_add_ps(m, _mm512_cmp_ps_mask(m, _mm512_setzero_ps(), _CMP_LT_OQ), m, b);
    __m512 f = _mm512_roundscale_ps(_mm512_mul_ps(m, _mm512_set1_ps(scale)), _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    __m512i sector = _mm512_cvttps_epi32(f);
    sector = _mm512_max_epi32(sector, _mm512_setzero_si512());
    return _mm512_min_epi32(sector, _mm512_set1_epi32((int)(S - 1)));
}

/* The sectors of the lanes in of bearings (dx, dy) from a robot of heading h: exactly
   bearing_sector's, from the approximate angle of 16 lanes at once, with atan2f for the lanes
   within its error of an edge. */
static inline void sectors_of_lanes(__m512 vx, __m512 vy, __mmask16 in, float heading, int64_t S, float two_pi,
                                    float scale, int32_t* out) {
    const __m512 sign = _mm512_set1_ps(-0.0f), margin = _mm512_set1_ps(1e-4f);
    __m512 ax = _mm512_abs_ps(vx), ay = _mm512_abs_ps(vy);
    __mmask16 slow = _mm512_mask_cmp_ps_mask(in, _mm512_add_ps(ax, ay), _mm512_set1_ps(1e-30f), _CMP_LT_OQ);
    __m512 z = _mm512_div_ps(_mm512_min_ps(ax, ay), _mm512_max_ps(_mm512_max_ps(ax, ay), _mm512_set1_ps(1e-30f)));
    __m512 s = _mm512_mul_ps(z, z);
    __m512 p = _mm512_sub_ps(_mm512_mul_ps(_mm512_set1_ps(0.0208351f), s), _mm512_set1_ps(0.0851330f));
    p = _mm512_add_ps(_mm512_mul_ps(p, s), _mm512_set1_ps(0.1801410f));
    p = _mm512_sub_ps(_mm512_mul_ps(p, s), _mm512_set1_ps(0.3302995f));
    p = _mm512_add_ps(_mm512_mul_ps(p, s), _mm512_set1_ps(0.9998660f));
    p = _mm512_mul_ps(p, z);
    p = _mm512_mask_sub_ps(p, _mm512_cmp_ps_mask(ay, ax, _CMP_GT_OQ), _mm512_set1_ps(1.57079633f), p);
    p = _mm512_mask_sub_ps(p, _mm512_cmp_ps_mask(vx, _mm512_setzero_ps(), _CMP_LT_OQ), _mm512_set1_ps(3.14159265f), p);
    p = _mm512_mask_xor_ps(p, _mm512_cmp_ps_mask(vy, _mm512_setzero_ps(), _CMP_LT_OQ), p, sign);
    __m512 vh = _mm512_set1_ps(heading);
    __m512i lo = sector_lanes(_mm512_sub_ps(p, margin), vh, S, two_pi, scale, &slow);
    __m512i hi = sector_lanes(_mm512_add_ps(p, margin), vh, S, two_pi, scale, &slow);
    slow |= _mm512_mask_cmpneq_epi32_mask(in, lo, hi);
    _mm512_storeu_si512((void*)out, lo);
    slow &= in;
    if (slow) {
        float dx[LANES], dy[LANES];
        _mm512_storeu_ps(dx, vx); _mm512_storeu_ps(dy, vy);
        while (slow) {
            int l = __builtin_ctz((unsigned)slow);
            slow &= slow - 1;
            out[l] = (int32_t)sector_of(atan2f(dy[l], dx[l]), heading, S, two_pi, scale);
        }
    }
}

/* Each lane l of in: ring[sector[l]] = max(ring[sector[l]], 1 - d[l] / range); marks seen. */
static inline void ring_lanes(float* ring, __m512 vx, __m512 vy, __m512 vd, __mmask16 in, float heading, float range,
                              int64_t S, float two_pi, float scale, uint8_t* seen) {
    int32_t sector[LANES];
    float proximity[LANES];
    sectors_of_lanes(vx, vy, in, heading, S, two_pi, scale, sector);
    _mm512_storeu_ps(proximity, _mm512_sub_ps(_mm512_set1_ps(1.0f), _mm512_div_ps(vd, _mm512_set1_ps(range))));
    while (in) {
        int l = __builtin_ctz((unsigned)in);
        in &= in - 1;
        if (seen) seen[l] = 1;
        if (proximity[l] > ring[sector[l]]) ring[sector[l]] = proximity[l];
    }
}

/* Offsets (dx, dy) and distances of the n points (px, py) from (x, y); the lanes within range. */
static inline __mmask16 sensed_lanes(const float* px, const float* py, int64_t n, float x, float y, float range,
                                     __m512* vx, __m512* vy, __m512* vd) {
    __mmask16 valid = n >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << n) - 1u);
    *vx = _mm512_sub_ps(_mm512_maskz_loadu_ps(valid, px), _mm512_set1_ps(x));
    *vy = _mm512_sub_ps(_mm512_maskz_loadu_ps(valid, py), _mm512_set1_ps(y));
    *vd = _mm512_sqrt_ps(_mm512_fmadd_ps(*vy, *vy, _mm512_mul_ps(*vx, *vx)));
    return _mm512_mask_cmp_ps_mask(valid, *vd, _mm512_set1_ps(range), _CMP_LE_OQ);
}
#endif

/* Environments [e0, e1): situations (E, R, 2S) and observed (E, M) must be zero on entry. With
   count (E,) given, also the observed targets per environment, and with reward (E,) the team
   reward sign(count - previous). Returns 0, or -1 without memory. */
int64_t lq_sense(int64_t e0, int64_t e1, int64_t R, int64_t M, int64_t S, const float* robot_pos,
                 const float* robot_heading, const float* target_pos, const float* sensor_range, float two_pi,
                 float scale, float* situations, uint8_t* observed, const int64_t* previous, int64_t* count,
                 int64_t* reward) {
#if defined(__AVX512F__)
    float* xs = (float*)malloc(sizeof(float) * 2 * (M + R + 1));
    if (!xs) return -1;
    float *txs = xs, *tys = xs + M, *rxs = xs + 2 * M, *rys = xs + 2 * M + R;
#endif
    for (int64_t e = e0; e < e1; e++) {
        const float* rp = robot_pos + e * R * 2;
        const float* tp = target_pos + e * M * 2;
        uint8_t* seen = observed + e * M;
#if defined(__AVX512F__)
        for (int64_t m = 0; m < M; m++) { txs[m] = tp[2 * m]; tys[m] = tp[2 * m + 1]; }
        for (int64_t o = 0; o < R; o++) { rxs[o] = rp[2 * o]; rys[o] = rp[2 * o + 1]; }
#endif
        for (int64_t r = 0; r < R; r++) {
            float x = rp[2 * r], y = rp[2 * r + 1], heading = robot_heading[e * R + r], range = sensor_range[r];
            float* ring = situations + (e * R + r) * 2 * S;
#if defined(__AVX512F__)
            __m512 vx, vy, vd;
            for (int64_t m0 = 0; m0 < M; m0 += LANES) {
                __mmask16 in = sensed_lanes(txs + m0, tys + m0, M - m0, x, y, range, &vx, &vy, &vd);
                if (in) ring_lanes(ring, vx, vy, vd, in, heading, range, S, two_pi, scale, seen + m0);
            }
            for (int64_t o0 = 0; o0 < R; o0 += LANES) {
                __mmask16 in = sensed_lanes(rxs + o0, rys + o0, R - o0, x, y, range, &vx, &vy, &vd);
                if (r >= o0 && r < o0 + LANES) in &= (__mmask16)~(1u << (r - o0));
                if (in) ring_lanes(ring + S, vx, vy, vd, in, heading, range, S, two_pi, scale, NULL);
            }
#else
            for (int64_t m = 0; m < M; m++) {
                float dx = tp[2 * m] - x, dy = tp[2 * m + 1] - y;
                float d = sqrtf(fmaf(dy, dy, dx * dx));
                if (!(d <= range)) continue;
                seen[m] = 1;
                ring_put(ring, dx, dy, d, heading, range, S, two_pi, scale);
            }
            for (int64_t o = 0; o < R; o++) {
                if (o == r) continue;
                float dx = rp[2 * o] - x, dy = rp[2 * o + 1] - y;
                float d = sqrtf(fmaf(dy, dy, dx * dx));
                if (!(d <= range)) continue;
                ring_put(ring + S, dx, dy, d, heading, range, S, two_pi, scale);
            }
#endif
        }
        if (count) {
            int64_t c = 0;
            for (int64_t m = 0; m < M; m++) c += seen[m];
            count[e] = c;
            if (reward) reward[e] = (c > previous[e]) - (c < previous[e]);
        }
    }
#if defined(__AVX512F__)
    free(xs);
#endif
    return 0;
}

/* ------------------------------------------------------------------ CMOMMT motion
   lazyq_torch.sim.CMOMMT.step's torch ops, op for op in float32 (no fused multiply-add: the
   library is built with -ffp-contract=off), except the cos / sin of the headings, which torch
   computes between the two calls (its vectorised cos / sin are not the C library's):
   lq_step_headings before them, lq_step_positions after. Python scalars enter torch's ops as
   float32, so they come here as float32 too. */
static inline float clampf(float x, float lo, float hi) { return x < lo ? lo : (x > hi ? hi : x); }
static inline float wrapf(float a, float pi, float two_pi) { return py_remainder(a + pi, two_pi) - pi; }
static inline float norm2(float x, float y) { return sqrtf(fmaf(y, y, x * x)); }

static inline uint32_t mix32(uint32_t x);

/* counter_uniform(seed, stream, episode, t, env, target, 0) of lazyq_torch.sim.rng, from the state
   after the scalar prefix (seed, stream, episode, t). */
static inline float target_uniform(uint32_t prefix, int64_t env, int64_t target) {
    uint32_t h = mix32(mix32(mix32(prefix ^ (uint32_t)env) ^ (uint32_t)target) ^ 0u);
    return (float)(h >> 8) * (1.0f / 16777216.0f);
}

/* Robots: rotation and forward speed from the actions, new headings. Targets (move_targets):
   turn with probability p_turn to a uniform heading, the two uniforms of environment
   env0 + e and target m drawn from the prefixes turn_prefix and heading_prefix. */
int64_t lq_step_headings(int64_t E, int64_t R, int64_t M, const float* actions, const float* robot_heading,
                         const float* max_speed, float* robot_heading_out, float* forward_out,
                         int64_t move_targets, uint32_t turn_prefix, uint32_t heading_prefix, int64_t env0,
                         float p_turn, const float* target_heading, float* target_heading_out, float pi,
                         float two_pi) {
    for (int64_t e = 0; e < E; e++)
        for (int64_t r = 0; r < R; r++) {
            int64_t i = e * R + r;
            float rotation = clampf(actions[2 * i], -1.0f, 1.0f) * pi;
            forward_out[i] = clampf(actions[2 * i + 1], 0.0f, 1.0f) * max_speed[r];
            robot_heading_out[i] = wrapf(robot_heading[i] + rotation, pi, two_pi);
        }
    if (move_targets)
        for (int64_t e = 0; e < E; e++)
            for (int64_t m = 0; m < M; m++) {
                int64_t i = e * M + m;
                target_heading_out[i] = target_uniform(turn_prefix, env0 + e, m) < p_turn
                    ? wrapf(two_pi * target_uniform(heading_prefix, env0 + e, m), pi, two_pi) : target_heading[i];
            }
    return 0;
}

/* Scale a position back onto the disk when outside (CMOMMT._project_inside). */
static inline void project_inside(float* x, float* y, float radius) {
    float norm = norm2(*x, *y);
    float scale = norm > radius ? radius / (norm > 1e-12f ? norm : 1e-12f) : 1.0f;
    *x = *x * scale; *y = *y * scale;
}

/* Environments [e0, e1): robots move (cos / sin of their new headings given), targets move and
   bounce (cos / sin of their headings given; move_targets = 0 for static targets). Writes new
   positions and target headings. */
int64_t lq_step_positions(int64_t e0, int64_t e1, int64_t R, int64_t M, const float* robot_pos,
                          const float* robot_cos, const float* robot_sin, const float* forward, float* robot_pos_out,
                          int64_t move_targets, const float* target_pos, const float* target_heading,
                          const float* target_cos, const float* target_sin, const float* target_speed,
                          float* target_pos_out, float* target_heading_out, const float* arena_radius) {
    for (int64_t e = e0; e < e1; e++) {
        float radius = arena_radius[e];
        for (int64_t r = 0; r < R; r++) {
            int64_t i = e * R + r;
            float x = robot_pos[2 * i] + forward[i] * robot_cos[i];
            float y = robot_pos[2 * i + 1] + forward[i] * robot_sin[i];
            project_inside(&x, &y, radius);
            robot_pos_out[2 * i] = x; robot_pos_out[2 * i + 1] = y;
        }
        if (!move_targets) continue;
        for (int64_t m = 0; m < M; m++) {
            int64_t i = e * M + m;
            float ux = target_cos[i], uy = target_sin[i];
            float x = target_pos[2 * i] + target_speed[i] * ux;
            float y = target_pos[2 * i + 1] + target_speed[i] * uy;
            float heading = target_heading[i];
            float norm = norm2(x, y);
            if (norm > radius) {
                float safe = norm > 1e-12f ? norm : 1e-12f;
                float nx = x / safe, ny = y / safe;
                float overshoot = 2.0f * (norm - radius);
                float rx = x - overshoot * nx, ry = y - overshoot * ny;
                float along = 2.0f * (ux * nx + uy * ny);
                float mx = ux - along * nx, my = uy - along * ny;
                x = rx; y = ry;
                heading = atan2f(my, mx);
            }
            project_inside(&x, &y, radius);
            target_pos_out[2 * i] = x; target_pos_out[2 * i + 1] = y;
            target_heading_out[i] = heading;
        }
    }
    return 0;
}

/* ------------------------------------------------------------------ counter-based hash
   The sponge of lazyq_torch.sim.rng: h = mix32(h ^ c) per counter, over a broadcast 4-d grid.
   Round r takes the scalar scalars[r] (kinds[r] == 0) or the int64 tensor ptrs[r] with element
   strides strides[4 r .. 4 r + 3] (0 on broadcast axes). mode 0: int64 hashes, 1: float32
   uniforms (h >> 8) * 2^-24. */
static inline uint32_t mix32(uint32_t x) {
    x ^= x >> 16; x *= 0x7FEB352Du; x ^= x >> 15; x *= 0x846CA68Bu; x ^= x >> 16;
    return x;
}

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
/* ------------------------------------------------------------------ random tie keys
   lazyq_torch.matchers.ties: row r of a search call with seeds (a, b) gives entry i the key
     key = sponge(a, r, i) << 31 | sponge(b, r, i) >> 1,  sponge(s, r, i) = mix32(mix32(h(s) ^ r) ^ i),
   h(s) = mix32(s * 0x9E3779B9 + 0x632BE5AB) (lazyq_torch.sim.rng.counter_hash), rows and indices
   modulo 2^32; each row returns its first w entries by (distance, key, index) ("random") or by
   (distance, index) ("index"). */
static inline uint32_t seed_state(uint32_t s) { return mix32(s * 0x9E3779B9u + 0x632BE5ABu); }

typedef struct { uint32_t a, b; int random; } tie_row;

static inline tie_row tie_row_of(int random, uint32_t ha, uint32_t hb, uint64_t r) {
    tie_row t = { mix32(ha ^ (uint32_t)r), mix32(hb ^ (uint32_t)r), random };
    return t;
}

static inline uint64_t tie_key(tie_row t, int64_t i) {
    uint32_t u = (uint32_t)i;
    return ((uint64_t)mix32(t.a ^ u) << 31) | (uint64_t)(mix32(t.b ^ u) >> 1);
}

typedef struct { float d; int64_t i; uint64_t key; } tentry;

static inline int tentry_lt(tentry x, tentry y) {
    if (x.d != y.d) return x.d < y.d;
    if (x.key != y.key) return x.key < y.key;
    return x.i < y.i;
}

/* Insert e into the ascending buf[lo..m) (m < capacity). */
static inline void tentry_insert(tentry* buf, int64_t lo, int64_t m, tentry e) {
    int64_t j = m;
    while (j > lo && tentry_lt(e, buf[j - 1])) { buf[j] = buf[j - 1]; j--; }
    buf[j] = e;
}

/* out[0..w) = the n (<= w) entries (ld, li) ordered by the tie rule; padding -1. buf: w entries. */
static void order_entries(const float* ld, const int64_t* li, int64_t n, int64_t w, tie_row t, tentry* buf,
                          int64_t* out) {
    for (int64_t j = 0; j < n; j++) {
        tentry e = { ld[j], li[j], t.random ? tie_key(t, li[j]) : 0 };
        tentry_insert(buf, 0, j, e);
    }
    for (int64_t j = 0; j < n; j++) out[j] = buf[j].i;
    for (int64_t j = n; j < w; j++) out[j] = -1;
}

/* Offer the lanes m of v (entries base + l, the largest indices so far) to the sorted list
   (w <= SL) while they stay below the admission bound; returns the new bound, at most cap. */
static inline float sl_offer_lanes(float* ld, int32_t* li, int64_t w, vec v, lanemask m, int64_t base,
                                   float worst, float cap) {
    float tmp[LANES];
    VSTORE(tmp, v);
    do {
        int l = __builtin_ctz((unsigned)m);
        m &= m - 1;
        if (tmp[l] < worst) {
            worst = sl_offer(ld, li, w, tmp[l], (int32_t)(base + l));
            if (worst > cap) worst = cap;
        }
    } while (m);
    return worst;
}

/* Canonical top-w of a dense row of n values: ascending by (value, index), padded (+inf, -1).
   row is readable up to a multiple of LANES (lanes past n are ignored). */
static void row_topw(const float* row, int64_t n, int64_t w, float* out_d, int64_t* out_i) {
    if (w <= SL) {
        float ld[SL]; int32_t li[SL];
        sl_init(ld, li);
        float worst = INFINITY;
        for (int64_t base = 0; base < n; base += LANES) {
            lanemask valid = valid_lanes(base, n);
            vec v = VLOAD(row + base);
            lanemask m = VLESS(valid, v, worst);
            if (m) worst = sl_offer_lanes(ld, li, w, v, m, base, worst, INFINITY);
        }
        sl_finish(ld, li, w, out_d, out_i);
        return;
    }
    heap_init(out_d, out_i, w);
    for (int64_t j = 0; j < n; j++) heap_offer(out_d, out_i, w, row[j], j);
    heap_finish(out_d, out_i, w);
}

/* Canonical top-w, among the entries whose key distance (ds_i + |x0 - Y0_i|) + |x1 - Y1_i| is
   below admit, of the n entries (ds: their situation distances, Y0, Y1: their weighted actions):
   ascending by (distance, index), padded with (+inf, -1). ds, Y0 and Y1 are readable up to a
   multiple of LANES (lanes past n are ignored). */
static void key_topw(const float* ds, const float* Y0, const float* Y1, int64_t n, float x0, float x1,
                     int64_t w, float admit, float* out_d, int64_t* out_i) {
    vec vx0 = VSET1(x0), vx1 = VSET1(x1);
    if (w <= SL) {
        float ld[SL]; int32_t li[SL];
        sl_init(ld, li);
        float worst = admit;
        for (int64_t base = 0; base < n; base += LANES) {
            lanemask valid = valid_lanes(base, n);
            vec v = VADD(VADD(VLOAD(ds + base), VABSDIFF(vx0, VLOAD(Y0 + base))), VABSDIFF(vx1, VLOAD(Y1 + base)));
            lanemask m = VLESS(valid, v, worst);
            if (m) worst = sl_offer_lanes(ld, li, w, v, m, base, worst, admit);
        }
        sl_finish(ld, li, w, out_d, out_i);
        return;
    }
    heap_init(out_d, out_i, w);
    for (int64_t i = 0; i < n; i++) {
        float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        if (v < admit) heap_offer(out_d, out_i, w, v, i);
    }
    heap_finish(out_d, out_i, w);
}

/* Merge (d, i) into the canonical ascending list (ld, li) of w entries (padding +inf / -1). */
static inline void canonical_offer(float* ld, int64_t* li, int64_t w, float d, int64_t i) {
    if (!(d < ld[w - 1] || (d == ld[w - 1] && (li[w - 1] < 0 || i < li[w - 1])))) return;
    int64_t j = w - 1;
    while (j > 0 && (ld[j - 1] > d || (ld[j - 1] == d && (li[j - 1] < 0 || li[j - 1] > i)))) {
        ld[j] = ld[j - 1]; li[j] = li[j - 1]; j--;
    }
    ld[j] = d; li[j] = i;
}

/* The tie state of one top-w search of a distinct query: its canonical top-(w + 1) (rd, ri:
   width entries) and, when the (w + 1)-th distance ties with the w-th (kth), the entries nearer
   than kth (near_d, near_i) and those at kth (tied, in index order), built on first use from the
   dense distances pool_d of entries 0 .. n_pool - 1. */
typedef struct {
    const float* rd; const int64_t* ri; int64_t width, w;
    const float* pool_d; int64_t n_pool;
    int boundary, runs, built;
    int64_t n_near, n_tied; float* near_d; int64_t* near_i; uint32_t* tied; uint32_t* hashes;
    uint64_t* sel_key; uint32_t* sel_id;  /* w entries each */
} tie_search;

static void tie_search_init(tie_search* s, const float* rd, const int64_t* ri, int64_t width, int64_t w,
                            float* near_d, int64_t* near_i, uint32_t* tied, uint32_t* hashes,
                            uint64_t* sel_key, uint32_t* sel_id) {
    s->rd = rd; s->ri = ri; s->width = width; s->w = w;
    s->sel_key = sel_key; s->sel_id = sel_id;
    s->pool_d = NULL; s->n_pool = 0;
    s->near_d = near_d; s->near_i = near_i; s->tied = tied; s->hashes = hashes;
    s->built = 0; s->n_near = 0; s->n_tied = 0;
    s->boundary = width > w && rd[w] == rd[w - 1] && isfinite(rd[w - 1]);
    int64_t have = width < w ? width : w;
    s->runs = 0;
    for (int64_t j = 1; j < have; j++) if (rd[j] == rd[j - 1] && isfinite(rd[j])) { s->runs = 1; break; }
}

/* Split the dense row v[0..n) at kth: the entries below it (values and indices) and those equal
   to it (indices), both in index order. */
static void split_at(const float* v, int64_t n, float kth, float* near_d, int64_t* near_i, int64_t* n_near,
                     uint32_t* tied, int64_t* n_tied) {
    int64_t nn = 0, nt = 0, j = 0;
#if defined(__AVX512F__)
    const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    const __m512 vk = _mm512_set1_ps(kth);
    for (; j < n; j += LANES) {
        __mmask16 valid = n - j >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << (n - j)) - 1u);
        __m512 x = _mm512_maskz_loadu_ps(valid, v + j);
        __mmask16 lt = _mm512_mask_cmp_ps_mask(valid, x, vk, _CMP_LT_OQ);
        __mmask16 eq = _mm512_mask_cmp_ps_mask(valid, x, vk, _CMP_EQ_OQ);
        while (lt) {
            int l = __builtin_ctz((unsigned)lt);
            lt &= lt - 1;
            near_d[nn] = v[j + l]; near_i[nn++] = j + l;
        }
        _mm512_mask_compressstoreu_epi32(tied + nt, eq, _mm512_add_epi32(lane, _mm512_set1_epi32((int)j)));
        nt += __builtin_popcount((unsigned)eq);
    }
#else
    for (; j < n; j++) {
        if (v[j] < kth) { near_d[nn] = v[j]; near_i[nn++] = j; }
        else if (v[j] == kth) tied[nt++] = (uint32_t)j;
    }
#endif
    *n_near = nn; *n_tied = nt;
}

/* pass[0..) = the positions j < T with h[j] < cut (cut <= 2^32 - 1), in order; returns their count. */
static int64_t below_cut(const uint32_t* h, int64_t T, uint32_t cut, int32_t* pass) {
    int64_t count = 0, j = 0;
#if defined(__AVX512F__)
    const __m512i lane = _mm512_set_epi32(15, 14, 13, 12, 11, 10, 9, 8, 7, 6, 5, 4, 3, 2, 1, 0);
    const __m512i vc = _mm512_set1_epi32((int)cut);
    for (; j < T; j += LANES) {
        __mmask16 valid = T - j >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << (T - j)) - 1u);
        __m512i x = _mm512_maskz_loadu_epi32(valid, h + j);
        __mmask16 m = _mm512_mask_cmplt_epu32_mask(valid, x, vc);
        _mm512_mask_compressstoreu_epi32(pass + count, m, _mm512_add_epi32(lane, _mm512_set1_epi32((int)j)));
        count += __builtin_popcount((unsigned)m);
    }
#else
    for (; j < T; j++) { pass[count] = (int32_t)j; count += h[j] < cut; }
#endif
    return count;
}

/* Boundary rows: every entry nearer than kth, then the w - n_near tied entries of smallest
   (key, index) ("random") or index ("index"). The keys' high halves are hashed in one
   vectorisable pass; the low half is computed only for entries that can enter. */
static void select_boundary(tie_search* s, tie_row t, tentry* buf, int64_t* out) {
    int64_t w = s->w, near = s->n_near, m = w - near, T = s->n_tied, count = 0;
    float kth = s->rd[w - 1];
    const uint32_t* tied = s->tied;
    tentry* chosen = buf + near;
    if (t.random) {
        uint32_t* h = s->hashes;
        uint32_t a = t.a;
        for (int64_t j = 0; j < T; j++) h[j] = mix32(a ^ tied[j]);
        /* The m smallest keys have the m smallest high halves (up to equal ones): keep only the
           entries below a cut that about m + 2 sqrt(m) + 4 of the T uniform hashes pass (exact
           whenever at least m pass; otherwise every entry is examined). */
        int64_t expect = m + 2 * (int64_t)sqrt((double)m) + 4;
        uint64_t cut = T > 2 * expect ? ((uint64_t)expect << 32) / (uint64_t)T : (1ull << 32);
        int64_t n_pass = 0;
        int32_t* pass = (int32_t*)(h + T);
        if (cut < (1ull << 32)) n_pass = below_cut(h, T, (uint32_t)cut, pass);
        if (n_pass < m) { n_pass = T; for (int64_t j = 0; j < T; j++) pass[j] = (int32_t)j; }
        /* the m smallest (key, index), ascending, by insertion into (sk, si) */
        uint64_t* sk = s->sel_key;
        uint32_t* si = s->sel_id;
        for (int64_t q = 0; q < n_pass; q++) {
            int64_t j = pass[q];
            uint64_t high = (uint64_t)h[j] << 31;
            if (count == m && high > sk[m - 1]) continue;  /* the low half is < 2^31 */
            uint64_t key = high | (uint64_t)(mix32(t.b ^ tied[j]) >> 1);
            uint32_t id = tied[j];
            int64_t pos;
            if (count < m) pos = count++;
            else if (key < sk[m - 1] || (key == sk[m - 1] && id < si[m - 1])) pos = m - 1;
            else continue;
            while (pos > 0 && (key < sk[pos - 1] || (key == sk[pos - 1] && id < si[pos - 1]))) {
                sk[pos] = sk[pos - 1]; si[pos] = si[pos - 1]; pos--;
            }
            sk[pos] = key; si[pos] = id;
        }
        for (int64_t j = 0; j < m; j++) { tentry e = { kth, (int64_t)si[j], sk[j] }; chosen[j] = e; }
    } else {
        for (int64_t j = 0; j < m; j++) { tentry e = { kth, (int64_t)tied[j], 0 }; chosen[j] = e; }
    }
    order_entries(s->near_d, s->near_i, near, near, t, buf, out);  /* buf[near..w): the chosen, in order */
    for (int64_t j = near; j < w; j++) out[j] = buf[j].i;
}

/* out (w,) = the row's entries by the tie rule t. */
static void tie_search_row(tie_search* s, tie_row t, tentry* buf, int64_t* out) {
    int64_t w = s->w, have = s->width < w ? s->width : w;
    if (s->boundary) {
        if (!s->built) {
            split_at(s->pool_d, s->n_pool, s->rd[w - 1], s->near_d, s->near_i, &s->n_near, s->tied, &s->n_tied);
            s->built = 1;
        }
        select_boundary(s, t, buf, out);
        return;
    }
    if (!s->runs || !t.random) {  /* canonical order is the rule's order */
        for (int64_t j = 0; j < have; j++) out[j] = s->ri[j];
        for (int64_t j = have; j < w; j++) out[j] = -1;
        return;
    }
    int64_t n = 0;
    for (int64_t j = 0; j < have; j++) if (s->ri[j] >= 0) n++;
    order_entries(s->rd, s->ri, n, w, t, buf, out);
}

/* lazyq_torch.aggregators over the utilities U of each (robot, candidate)'s similar set and the
   action comparator, as LazyQPolicy computes them with torch: aggregation 1 = min, 2 = mean
   (sum / count; exact sums of the integer utilities), 3 = max; -inf for a set without a valid
   entry and for a padded candidate; best = the first candidate of the greatest bound. */
/* The bound of one similar set (k entries, -1 padding): -inf without a valid entry. */
static inline float set_bound(const int64_t* set, int64_t k, const float* U, int64_t aggregation) {
    float acc = aggregation == 1 ? INFINITY : (aggregation == 3 ? -INFINITY : 0.0f);
    int64_t count = 0;
    for (int64_t j = 0; j < k; j++) {
        if (set[j] < 0) continue;
        float v = U[set[j]];
        if (aggregation == 1) acc = v < acc ? v : acc;
        else if (aggregation == 3) acc = v > acc ? v : acc;
        else acc = acc + v;
        count++;
    }
    return count ? (aggregation == 2 ? acc / (float)count : acc) : -INFINITY;
}

static void aggregate_rows(const int64_t* rows, int64_t n_rows, int64_t K, int64_t k, const int64_t* candidates,
                           const int64_t* similar, const float* U, int64_t aggregation, float* bounds, int64_t* best) {
    for (int64_t r = 0; r < n_rows; r++) {
        int64_t b = rows[r], choice = 0;
        for (int64_t c = 0; c < K; c++) {
            float value = candidates[b * K + c] >= 0 ? set_bound(similar + (b * K + c) * k, k, U, aggregation) : -INFINITY;
            bounds[b * K + c] = value;
            if (value > bounds[b * K + choice]) choice = c;
        }
        best[b] = choice;
    }
}

/* A key search's tie state from its canonical list (sd, si); on a boundary tie, its pool: the key
   distances of every entry to [s, y_e] (keyd). */
static void pair_ties(tie_search* ks, const float* sd, const int64_t* si, int64_t ws, int64_t k, const float* ds,
                      const float* Y0, const float* Y1, const float* A, int64_t N, int64_t e, float* keyd,
                      float* list_d, int64_t* list_i, uint32_t* tied, uint32_t* hashes, uint64_t* sel_key,
                      uint32_t* sel_id) {
    tie_search_init(ks, sd, si, ws < N ? ws : N, k, list_d, list_i, tied, hashes, sel_key, sel_id);
    if (ks->boundary) {
        float x0 = A[2 * e], x1 = A[2 * e + 1];
        for (int64_t i = 0; i < N; i++) keyd[i] = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        ks->pool_d = keyd; ks->n_pool = N;
    }
}

/* The canonical top-ws (sd, si) of the key [s, y_e] for a situation s with distances ds to the
   entries and canonical top-wc (cd, ci): only entries below a bound of the k-th distance are
   admitted (the largest key distance of e's precomputed near entries), and when that bound is
   below the situation's (K+1)-th distance only the wc candidates are checked. */
static void pair_scan(const float* ds, const float* Y0, const float* Y1, const float* A, const int64_t* neighbours,
                      int64_t N, int64_t k, int64_t ws, int64_t wc, const float* cd, const int64_t* ci, int64_t e,
                      float* sd, int64_t* si) {
    float x0 = A[2 * e], x1 = A[2 * e + 1];
    /* k entries at key distances <= bound: the k-th distance is at most bound */
    float bound = neighbours ? -INFINITY : INFINITY;
    for (int64_t j = 0; neighbours && j < k; j++) {
        int64_t i = neighbours[e * k + j];
        if (i < 0) { bound = INFINITY; break; }
        float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        if (v > bound) bound = v;
    }
    float admit = isfinite(bound) ? nextafterf(bound, INFINITY) : INFINITY;
    if (wc == N || admit <= cd[wc - 1]) {
        /* Every entry outside the situation's canonical top-wc has a situation distance
           >= cd[wc - 1] >= admit, hence a key distance >= admit: only those wc entries
           can enter (with k = 1 the bound is the candidate's own distance: the usual case). */
        for (int64_t j = 0; j < ws; j++) { sd[j] = INFINITY; si[j] = -1; }
        for (int64_t j = 0; j < wc; j++) {
            int64_t i = ci[j];
            if (i < 0) continue;
            float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
            if (v < admit) canonical_offer(sd, si, ws, v, i);
        }
    } else {
        key_topw(ds, Y0, Y1, N, x0, x1, ws, admit, sd, si);
    }
}

#define MAX_LEVELS 4

/* The index of the utility level vstar: the g entries of utility > vstar (their indices at
   level_list + level Np, their weighted actions at level_y + 2 level Np and + (2 level + 1) Np,
   zero padded to Np), made on first use; -1 when MAX_LEVELS levels are in use. */
static int64_t utility_level(float vstar, const float* U, const float* Y0, const float* Y1, int64_t N, int64_t Np,
                             int64_t* n_levels, float* level_value, int64_t* level_count, int32_t* level_list,
                             float* level_y) {
    for (int64_t level = 0; level < *n_levels; level++) if (level_value[level] == vstar) return level;
    if (*n_levels == MAX_LEVELS) return -1;
    int64_t level = (*n_levels)++, g = 0;
    int32_t* gl = level_list + level * Np;
    float *gy0 = level_y + 2 * level * Np, *gy1 = gy0 + Np;
    for (int64_t i = 0; i < N; i++)
        if (U[i] > vstar) { gy0[g] = Y0[i]; gy1[g] = Y1[i]; gl[g++] = (int32_t)i; }
    for (int64_t q = g; q < Np; q++) { gy0[q] = 0.0f; gy1[q] = 0.0f; gl[q] = 0; }
    level_value[level] = vstar; level_count[level] = g;
    return level;
}

/* For the min aggregation: whether candidate entry e's bound (the least utility of its k nearest
   keys) is certainly <= vstar, without its scan. G = the g entries of utility > vstar (gl, their
   weighted actions gy0, gy1, each padded to a multiple of LANES); the bound exceeds vstar only if
   all k nearest keys are in G: impossible when g < k, or when an entry outside G (e itself, or
   one of its precomputed near entries) is strictly nearer than the k-th nearest member of G,
   i.e. when fewer than k members of G are within the distance dw of the nearest such witness
   (a witness nearer than the k-th member comes before it in any tie order). */
static int bound_refuted(const float* ds, const float* Y0, const float* Y1, const float* A, const float* U,
                         const int64_t* neighbours, int64_t k, int64_t e, float vstar, const int32_t* gl,
                         const float* gy0, const float* gy1, int64_t g) {
    if (g < k) return 1;
    float x0 = A[2 * e], x1 = A[2 * e + 1];
    float dw = U[e] > vstar ? INFINITY : ds[e];  /* e's own key distance: ds[e] + 0 + 0 */
    for (int64_t j = 0; neighbours && j < k; j++) {
        int64_t i = neighbours[e * k + j];
        if (i < 0 || U[i] > vstar) continue;
        float v = (ds[i] + fabsf(x0 - Y0[i])) + fabsf(x1 - Y1[i]);
        if (v < dw) dw = v;
    }
    if (!(dw < INFINITY)) return 0;
    int64_t within = 0;
#if defined(__AVX512F__)
    const __m512 vx0 = _mm512_set1_ps(x0), vx1 = _mm512_set1_ps(x1), vdw = _mm512_set1_ps(dw);
    for (int64_t q = 0; q < g; q += LANES) {
        __mmask16 valid = g - q >= LANES ? (__mmask16)0xFFFF : (__mmask16)((1u << (g - q)) - 1u);
        __m512i idx = _mm512_maskz_loadu_epi32(valid, gl + q);
        __m512 d = _mm512_mask_i32gather_ps(_mm512_setzero_ps(), valid, idx, ds, 4);
        d = _mm512_add_ps(_mm512_add_ps(d, _mm512_abs_ps(_mm512_sub_ps(vx0, _mm512_loadu_ps(gy0 + q)))),
                          _mm512_abs_ps(_mm512_sub_ps(vx1, _mm512_loadu_ps(gy1 + q))));
        within += __builtin_popcount((unsigned)_mm512_mask_cmp_ps_mask(valid, d, vdw, _CMP_LE_OQ));
        if (within >= k) return 0;
    }
#else
    for (int64_t q = 0; q < g; q++) {
        int64_t i = gl[q];
        if ((ds[i] + fabsf(x0 - gy0[q])) + fabsf(x1 - gy1[q]) <= dw && ++within >= k) return 0;
    }
#endif
    return 1;
}

/* The two searches of a lazy-Q decision (DESIGN §4) for robots Q (B, D), rows row0 .. row0 + B - 1
   of the call: candidates (B, K), the K nearest entries by situation; similar (B, K, k), for each
   (robot, candidate c) the k nearest entries to the key [s, A[max(c, 0)]] in the key space
   [s_i, A_i] (A: the weighted actions, (N, 2)). Each search breaks ties by its rule and seeds as
   lazyq_torch.matchers.ties does (key rows: (row0 + b) K + c), over the distances the kernel
   searches compute, so the result equals two searches of the kernel matchers bit for bit.

   Per distinct situation (robots with bit-equal situations share everything but their tie
   keys): the dense situation distances ds (8 queries at a time), the candidates from them, and
   for each distinct candidate entry e one scan of the key distances ds_i + |y_e - y_i|_1 that
   admits only entries below a bound of the k-th distance: the largest key distance of e's
   precomputed near entries (neighbours (N, k), or NULL for no bound). A boundary tie gathers
   every entry at the k-th distance once per distinct search; each row then picks its own.
   Y: the weighted actions by column (2, N). block_cols: lq_block_columns of P, or NULL (then
   computed here when D <= 64). candidates, similar, bounds, best may be NULL (then
   allocated here); with chosen (B, 2) given, the chosen candidates' rows of action_table. With
   the min aggregation and neither similar nor bounds asked for, a robot's candidates are taken
   in order and one is searched only when its bound could exceed the best so far (see
   bound_refuted): the same choice, most scans skipped. Returns 0, -1 without memory, -2 for a
   non-finite query. */
int64_t lq_lazy_sets(const float* Q, int64_t B, int64_t D, const float* P, const float* A, const float* Y,
                     const int64_t* neighbours, int64_t N, int64_t K, int64_t k, int64_t random_c, uint32_t ca, uint32_t cb,
                     int64_t random_s, uint32_t sa, uint32_t sb, int64_t row0,
                     int64_t* candidates, int64_t* similar, const float* utilities, int64_t aggregation,
                     float* bounds, int64_t* best, const float* action_table, float* chosen,
                     const uint64_t* block_cols) {
    if (B <= 0) return 0;
    for (int64_t i = 0; i < B * D; i++) if (!isfinite(Q[i])) return -2;
    int64_t wc = K + 1 < N ? K + 1 : N, ws = k + 1, wmax = K > k ? K : k;
    int64_t nblocks = (N + LANES - 1) / LANES, Np = nblocks * LANES, status = -1, U = 0;
    uint32_t hca = seed_state(ca), hcb = seed_state(cb), hsa = seed_state(sa), hsb = seed_state(sb);
    int64_t *inverse = NULL, *first = NULL, *row_start = NULL, *row_list = NULL, *stamp = NULL, *pair_of = NULL,
            *pair_entry = NULL, *slot_pair = NULL, *slot_start = NULL, *slot_list = NULL, *list_i = NULL,
            *ci = NULL, *si = NULL;
    float *Qu = NULL, *ds8 = NULL, *list_d = NULL, *keyd = NULL, *cd = NULL, *sd = NULL;
    uint32_t *tied = NULL, *hashes = NULL;
    uint64_t *own_cols = NULL, *sel_key = NULL;
    const uint64_t* cols = block_cols;
    uint32_t* sel_id = NULL;
    float* Yp = NULL;  /* the weighted actions by column, each padded to Np with zeros */
    const float *Y0 = NULL, *Y1 = NULL;
    tentry* buf = NULL;
#define LQ_ALLOC(p, type, count) do { p = (type*)malloc(sizeof(type) * ((count) > 0 ? (count) : 1)); if (!p) goto done; } while (0)
    int64_t *own_candidates = NULL, *own_similar = NULL, *own_best = NULL;
    float* own_bounds = NULL;
    /* The decision alone with the min aggregation (no sets or bounds asked for): candidates
       whose bound cannot beat the best so far are not searched (bound_refuted). */
    int prune = aggregation == 1 && chosen && utilities && !similar && !bounds && N > k && k <= 64;
    int64_t n_levels = 0, *level_count = NULL;
    float *level_value = NULL, *level_y = NULL, *pair_d = NULL;
    int64_t* pair_i = NULL;
    int32_t* level_list = NULL;
    uint8_t* pair_done = NULL;
    int8_t* pair_refuted = NULL;
    if (!candidates) { LQ_ALLOC(own_candidates, int64_t, B * K); candidates = own_candidates; }
    if (!similar) { LQ_ALLOC(own_similar, int64_t, B * K * k); similar = own_similar; }
    if (aggregation && !bounds) { LQ_ALLOC(own_bounds, float, B * K); bounds = own_bounds; }
    if (aggregation && !best) { LQ_ALLOC(own_best, int64_t, B); best = own_best; }
    if (prune) {
        LQ_ALLOC(level_count, int64_t, MAX_LEVELS); LQ_ALLOC(level_value, float, MAX_LEVELS);
        LQ_ALLOC(level_list, int32_t, MAX_LEVELS * Np); LQ_ALLOC(level_y, float, 2 * MAX_LEVELS * Np);
        LQ_ALLOC(pair_done, uint8_t, B * K); LQ_ALLOC(pair_d, float, B * K * ws); LQ_ALLOC(pair_i, int64_t, B * K * ws);
        LQ_ALLOC(pair_refuted, int8_t, B * K * MAX_LEVELS);
    }
    LQ_ALLOC(inverse, int64_t, B); LQ_ALLOC(first, int64_t, B);
    LQ_ALLOC(ds8, float, 8 * Np); LQ_ALLOC(Yp, float, 2 * Np); LQ_ALLOC(list_d, float, N); LQ_ALLOC(list_i, int64_t, N);
    LQ_ALLOC(tied, uint32_t, N); LQ_ALLOC(hashes, uint32_t, 2 * N);
    LQ_ALLOC(keyd, float, N); LQ_ALLOC(stamp, int64_t, N); LQ_ALLOC(pair_of, int64_t, N);
    LQ_ALLOC(cd, float, wc); LQ_ALLOC(ci, int64_t, wc); LQ_ALLOC(sd, float, ws); LQ_ALLOC(si, int64_t, ws);
    LQ_ALLOC(buf, tentry, wmax + 1); LQ_ALLOC(sel_key, uint64_t, wmax + 1); LQ_ALLOC(sel_id, uint32_t, wmax + 1);
    LQ_ALLOC(pair_entry, int64_t, B * K); LQ_ALLOC(slot_pair, int64_t, B * K);
    LQ_ALLOC(slot_start, int64_t, B * K + 1); LQ_ALLOC(slot_list, int64_t, B * K);
    if (!cols && D <= 64) { LQ_ALLOC(own_cols, uint64_t, nblocks); lq_block_columns(P, D, nblocks, own_cols); cols = own_cols; }
    for (int64_t i = 0; i < 2 * Np; i++) Yp[i] = 0.0f;
    memcpy(Yp, Y, sizeof(float) * N); memcpy(Yp + Np, Y + N, sizeof(float) * N);
    Y0 = Yp; Y1 = Yp + Np;
    U = lq_unique_rows(Q, B, D, inverse, first);
    if (U < 0) goto done;
    LQ_ALLOC(Qu, float, U * D);
    for (int64_t u = 0; u < U; u++) memcpy(Qu + u * D, Q + first[u] * D, sizeof(float) * D);
    /* rows of each distinct situation (CSR) */
    LQ_ALLOC(row_start, int64_t, U + 1); LQ_ALLOC(row_list, int64_t, B);
    for (int64_t u = 0; u <= U; u++) row_start[u] = 0;
    for (int64_t b = 0; b < B; b++) row_start[inverse[b] + 1]++;
    for (int64_t u = 0; u < U; u++) row_start[u + 1] += row_start[u];
    for (int64_t u = 0; u < U; u++) first[u] = row_start[u];
    for (int64_t b = 0; b < B; b++) row_list[first[inverse[b]]++] = b;
    for (int64_t i = 0; i < N; i++) stamp[i] = -1;

    for (int64_t g0 = 0; g0 < U; g0 += 8) {
        int64_t G = U - g0 < 8 ? U - g0 : 8;
        if (cols) {
            if (G == 8) sparse_scan(8, Qu + g0 * D, D, P, Np, 0, nblocks, cols, ds8);
            else for (int64_t g = 0; g < G; g++) sparse_scan(1, Qu + (g0 + g) * D, D, P, Np, 0, nblocks, cols, ds8 + g * Np);
        } else if (G == 8) dense_scan(8, Qu + g0 * D, D, P, Np, 0, nblocks, ds8);
        else for (int64_t g = 0; g < G; g++) dense_scan(1, Qu + (g0 + g) * D, D, P, Np, 0, nblocks, ds8 + g * Np);
        for (int64_t g = 0; g < G; g++) {
            int64_t u = g0 + g;
            const float* ds = ds8 + g * Np;  /* lanes N .. Np - 1: distances to the zero padding */
            /* candidates of the rows of u */
            row_topw(ds, N, wc, cd, ci);
            tie_search cs;
            tie_search_init(&cs, cd, ci, wc, K, list_d, list_i, tied, hashes, sel_key, sel_id);
            cs.pool_d = ds; cs.n_pool = N;
            int64_t n_pairs = 0;
            for (int64_t r = row_start[u]; r < row_start[u + 1]; r++) {
                int64_t b = row_list[r];
                tie_search_row(&cs, tie_row_of((int)random_c, hca, hcb, (uint64_t)(row0 + b)), buf, candidates + b * K);
                for (int64_t c = 0; c < K; c++) {
                    int64_t e = candidates[b * K + c];
                    if (e < 0) e = 0;
                    if (stamp[e] != u) { stamp[e] = u; pair_of[e] = n_pairs; pair_entry[n_pairs++] = e; }
                    slot_pair[(r - row_start[u]) * K + c] = pair_of[e];
                }
            }
            if (prune) {
                /* Row by row, candidates in order: a candidate is searched only when its bound
                   could beat the best so far (bound_refuted); its pair's scan is done once. */
                memset(pair_done, 0, (size_t)n_pairs);
                memset(pair_refuted, -1, (size_t)(n_pairs * MAX_LEVELS));
                for (int64_t r = row_start[u]; r < row_start[u + 1]; r++) {
                    int64_t b = row_list[r], choice = 0;
                    float vstar = -INFINITY;
                    for (int64_t c = 0; c < K; c++) {
                        int64_t e = candidates[b * K + c];
                        if (e < 0) continue;  /* padding: -inf, never above the best */
                        int64_t p = pair_of[e];
                        if (c > 0 && vstar > -INFINITY) {
                            int64_t level = utility_level(vstar, utilities, Y0, Y1, N, Np, &n_levels, level_value,
                                                          level_count, level_list, level_y);
                            if (level >= 0 && level_count[level] * 4 <= N) {
                                int8_t* known = pair_refuted + p * MAX_LEVELS + level;
                                if (*known < 0)
                                    *known = (int8_t)bound_refuted(ds, Y0, Y1, A, utilities, neighbours, k, e, vstar,
                                                                   level_list + level * Np, level_y + 2 * level * Np,
                                                                   level_y + (2 * level + 1) * Np, level_count[level]);
                                if (*known) continue;
                            }
                        }
                        if (!pair_done[p]) {
                            pair_scan(ds, Y0, Y1, A, neighbours, N, k, ws, wc, cd, ci, e, pair_d + p * ws, pair_i + p * ws);
                            pair_done[p] = 1;
                        }
                        tie_search ks;
                        pair_ties(&ks, pair_d + p * ws, pair_i + p * ws, ws, k, ds, Y0, Y1, A, N, e, keyd, list_d, list_i,
                                  tied, hashes, sel_key, sel_id);
                        int64_t* set = similar + (b * K + c) * k;
                        tie_search_row(&ks, tie_row_of((int)random_s, hsa, hsb, (uint64_t)(row0 * K + b * K + c)), buf, set);
                        float value = set_bound(set, k, utilities, 1);
                        if (value > vstar) { choice = c; vstar = value; }  /* the first greatest bound */
                    }
                    best[b] = choice;
                }
                continue;
            }
            /* slots of each pair (CSR over the local slots (r - row_start[u]) K + c) */
            int64_t n_slots = (row_start[u + 1] - row_start[u]) * K;
            for (int64_t p = 0; p <= n_pairs; p++) slot_start[p] = 0;
            for (int64_t s = 0; s < n_slots; s++) slot_start[slot_pair[s] + 1]++;
            for (int64_t p = 0; p < n_pairs; p++) slot_start[p + 1] += slot_start[p];
            for (int64_t s = 0; s < n_slots; s++) slot_list[slot_start[slot_pair[s]]++] = s;
            for (int64_t p = n_pairs; p > 0; p--) slot_start[p] = slot_start[p - 1];
            slot_start[0] = 0;
            for (int64_t p = 0; p < n_pairs; p++) {
                int64_t e = pair_entry[p];
                pair_scan(ds, Y0, Y1, A, neighbours, N, k, ws, wc, cd, ci, e, sd, si);
                tie_search ks;
                pair_ties(&ks, sd, si, ws, k, ds, Y0, Y1, A, N, e, keyd, list_d, list_i, tied, hashes, sel_key, sel_id);
                for (int64_t q = slot_start[p]; q < slot_start[p + 1]; q++) {
                    int64_t local = slot_list[q], b = row_list[row_start[u] + local / K], c = local % K;
                    int64_t slot = b * K + c;
                    tie_search_row(&ks, tie_row_of((int)random_s, hsa, hsb, (uint64_t)(row0 * K + slot)), buf,
                                   similar + slot * k);
                }
            }
            if (aggregation) aggregate_rows(row_list + row_start[u], row_start[u + 1] - row_start[u], K, k,
                                            candidates, similar, utilities, aggregation, bounds, best);
        }
    }
    if (aggregation && chosen)  /* the chosen candidate's action (the first candidate when none is valid) */
        for (int64_t b = 0; b < B; b++) {
            int64_t e = candidates[b * K + best[b]];
            e = e < 0 ? 0 : e;
            chosen[2 * b] = action_table[2 * e]; chosen[2 * b + 1] = action_table[2 * e + 1];
        }
    status = 0;
done:
#undef LQ_ALLOC
    free(inverse); free(first); free(row_start); free(row_list); free(stamp); free(pair_of); free(pair_entry);
    free(slot_pair); free(slot_start); free(slot_list); free(list_i); free(ci); free(si);
    free(Qu); free(ds8); free(list_d); free(keyd); free(cd); free(sd); free(buf); free(tied); free(hashes); free(own_cols);
    free(sel_key); free(sel_id); free(Yp);
    free(own_candidates); free(own_similar); free(own_bounds); free(own_best);
    free(level_count); free(level_value); free(level_list); free(pair_done); free(pair_d); free(pair_i); free(pair_refuted); free(level_y);
    return status;
}
"""

_FLAGS = ["-O3", "-march=native", "-std=gnu11", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off"]

_lock = threading.Lock()
_enabled = os.environ.get("LAZYQ_KERNELS", "1").strip().lower() not in ("0", "false", "no", "off")
_pool: Optional[concurrent.futures.ThreadPoolExecutor] = None
_pool_size = 0

_I64 = ctypes.c_int64
_PTR = ctypes.c_void_p


def set_enabled(enabled: bool) -> None:
    """Turn the compiled kernels on or off for this process (off: every caller uses torch)."""
    global _enabled
    _enabled = bool(enabled)


def enabled() -> bool:
    """Whether the kernels may be used (they may still fail to build: see :func:`library`)."""
    return _enabled


class BuildOnce:
    """A compiled library built on first use, once per process (thread-safe).

    Args:
        build: returns the loaded, declared library; any exception means "use torch".
        fallback: what the ``RuntimeWarning`` says when the build fails (once; the reason is
            kept in :attr:`failure`).
    """

    instances: list["BuildOnce"] = []
    """Every loader made (module-level singletons), for the after-fork reset."""

    def __init__(self, build: Callable[[], ctypes.CDLL], fallback: str) -> None:
        BuildOnce.instances.append(self)
        self._build, self._fallback = build, fallback
        self._lock = threading.Lock()
        self._tried = False
        self.library: Optional[ctypes.CDLL] = None
        self.failure: Optional[str] = None

    def get(self) -> Optional[ctypes.CDLL]:
        """The library, building it on the first call; None when it does not build."""
        if self._tried:
            return self.library
        with self._lock:
            if not self._tried:
                try:
                    self.library = self._build()
                except Exception as error:  # any failure means: use torch
                    self.failure = str(error)
                    warnings.warn(f"lazyq_torch: {self._fallback} ({error})", RuntimeWarning, stacklevel=3)
                self._tried = True
        return self.library

    def after_fork(self) -> None:
        """In a forked child: a fresh lock (another thread may have held the parent's)."""
        self._lock = threading.Lock()


def failure() -> Optional[str]:
    """Why the library could not be built or loaded, or None."""
    return _kernels.failure


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    return platform.processor()


def _cache_dirs() -> list[Path]:
    dirs = []
    if os.environ.get("LAZYQ_KERNEL_CACHE"):
        dirs.append(Path(os.environ["LAZYQ_KERNEL_CACHE"]))
    dirs.append(Path.home() / ".cache" / "lazyq_torch")
    dirs.append(Path(tempfile.gettempdir()) / f"lazyq_torch_kernels_{os.getuid() if hasattr(os, 'getuid') else 0}")
    return dirs


def _compiler() -> Optional[str]:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def compile_library(source: str, name: str) -> ctypes.CDLL:
    """Compile C ``source`` into ``<cache>/<name>_<digest>.so`` (once) and load it.

    The digest covers the source, the flags, the compiler's version and the CPU, so a changed
    source or machine builds anew; the build is atomic (a temporary file renamed into place), so
    concurrent builders never see half a file. The first writable cache directory is used.
    """
    compiler = _compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found (set CC, or install gcc)")
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=60).stdout
    digest = hashlib.sha256("\0".join([source, " ".join(_FLAGS), version, _cpu_signature(), platform.machine(),
                                       sys.platform]).encode()).hexdigest()[:16]
    errors = []
    for directory in _cache_dirs():
        target = directory / f"{name}_{digest}.so"
        try:
            if not target.exists():
                directory.mkdir(parents=True, exist_ok=True)
                with tempfile.TemporaryDirectory(dir=directory) as scratch:
                    source_path = Path(scratch) / f"{name}.c"
                    source_path.write_text(source)
                    built = Path(scratch) / f"{name}.so"
                    result = subprocess.run([compiler, *_FLAGS, str(source_path), "-o", str(built), "-lm"],
                                            capture_output=True, text=True, timeout=300)
                    if result.returncode != 0:
                        raise RuntimeError(f"{compiler} failed:\n{result.stderr[-2000:]}")
                    os.replace(built, target)  # atomic: concurrent builders never see half a file
            return ctypes.CDLL(str(target))
        except (OSError, RuntimeError, subprocess.SubprocessError) as error:
            errors.append(f"{directory}: {error}")
            if "failed:" in str(error):
                break  # the source does not compile here: another directory will not help
    raise RuntimeError("; ".join(errors))


def _build() -> ctypes.CDLL:
    lib = compile_library(SOURCE, "lazyq_kernels")
    _declare(lib)
    return lib


def _declare(lib: ctypes.CDLL) -> None:
    lib.lq_version.restype = _I64
    lib.lq_has_avx512.restype = _I64
    lib.lq_l1_topk.argtypes = [_PTR, _I64, _I64, _PTR, _I64, _I64, _I64, _I64, _PTR, _PTR]
    lib.lq_l1_topk.restype = _I64
    lib.lq_l1_dense.argtypes = [_PTR, _I64, _I64, _PTR, _I64, _PTR]
    lib.lq_l1_dense.restype = _I64
    lib.lq_l1_select.argtypes = [_PTR, _I64, _I64, _PTR, _I64, _I64, _PTR, _PTR]
    lib.lq_l1_select.restype = _I64
    lib.lq_unique_rows.argtypes = [_PTR, _I64, _I64, _PTR, _PTR]
    lib.lq_unique_rows.restype = _I64
    lib.lq_unique_rows_sorted.argtypes = [_PTR, _I64, _I64, _PTR, _PTR]
    lib.lq_unique_rows_sorted.restype = _I64
    lib.lq_sense.argtypes = [_I64, _I64, _I64, _I64, _I64, _PTR, _PTR, _PTR, _PTR, ctypes.c_float, ctypes.c_float,
                             _PTR, _PTR, _PTR, _PTR, _PTR]
    lib.lq_sense.restype = _I64
    lib.lq_step_headings.argtypes = [_I64, _I64, _I64, _PTR, _PTR, _PTR, _PTR, _PTR, _I64, ctypes.c_uint32,
                                     ctypes.c_uint32, _I64, ctypes.c_float, _PTR, _PTR, ctypes.c_float, ctypes.c_float]
    lib.lq_step_headings.restype = _I64
    lib.lq_step_positions.argtypes = [_I64, _I64, _I64, _I64, _PTR, _PTR, _PTR, _PTR, _PTR, _I64, _PTR, _PTR, _PTR,
                                      _PTR, _PTR, _PTR, _PTR, _PTR]
    lib.lq_step_positions.restype = _I64
    lib.lq_counter_hash.argtypes = [ctypes.c_uint32, _I64, _PTR, _PTR, _PTR, _PTR, _PTR, _I64, _PTR]
    lib.lq_counter_hash.restype = _I64
    lib.lq_lazy_sets.argtypes = [_PTR, _I64, _I64, _PTR, _PTR, _PTR, _PTR, _I64, _I64, _I64, _I64, ctypes.c_uint32,
                                 ctypes.c_uint32, _I64, ctypes.c_uint32, ctypes.c_uint32, _I64, _PTR, _PTR, _PTR, _I64,
                                 _PTR, _PTR, _PTR, _PTR, _PTR]
    lib.lq_lazy_sets.restype = _I64
    lib.lq_block_columns.argtypes = [_PTR, _I64, _I64, _PTR]
    lib.lq_block_columns.restype = _I64


_kernels = BuildOnce(_build, "compiled kernels unavailable, using torch fallbacks")


def library() -> Optional[ctypes.CDLL]:
    """The loaded kernel library, building it on the first call; None when disabled or unbuildable.

    A build failure is reported once as a ``RuntimeWarning`` and remembered (:func:`failure`).
    """
    return _kernels.get() if _enabled else None


def available() -> bool:
    """True when the kernels are enabled and built."""
    return library() is not None


def has_avx512() -> bool:
    """Whether the built library uses AVX-512 (False when unavailable)."""
    lib = library()
    return bool(lib is not None and lib.lq_has_avx512())


def pointer(tensor: torch.Tensor) -> ctypes.c_void_p:
    """Address of a contiguous CPU tensor's data for a kernel argument."""
    return ctypes.c_void_p(tensor.data_ptr())


def n_threads() -> int:
    """Threads a large kernel call is split over: torch's intra-op setting."""
    return max(1, torch.get_num_threads())


def run_parallel(task: Callable[[int, int], None], n_items: int, n_parts: int) -> None:
    """Run ``task(start, stop)`` over ``n_parts`` contiguous slices of ``range(n_items)``.

    One part runs inline; more run on a shared thread pool (the kernels release the GIL).
    """
    global _pool, _pool_size
    n_parts = max(1, min(n_parts, n_items))
    if n_parts == 1:
        task(0, n_items)
        return
    bounds = [n_items * part // n_parts for part in range(n_parts + 1)]
    with _lock:
        if _pool is None or _pool_size < n_parts - 1:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = concurrent.futures.ThreadPoolExecutor(max_workers=n_parts - 1,
                                                          thread_name_prefix="lazyq_kernel")
            _pool_size = n_parts - 1
        pool = _pool
    futures = [pool.submit(task, bounds[part], bounds[part + 1]) for part in range(1, n_parts)]
    task(bounds[0], bounds[1])
    for future in futures:
        future.result()


def _after_fork_in_child() -> None:
    """A forked process (parallel sweeps) has none of the parent's pool threads: start afresh."""
    global _pool, _pool_size, _lock
    _pool, _pool_size, _lock = None, 0, threading.Lock()
    for loader in BuildOnce.instances:
        loader.after_fork()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def check(status: int, name: str) -> None:
    if status != 0:
        raise MemoryError(f"lazyq_torch kernel {name} could not allocate its work buffers")


__all__: Sequence[str] = [
    "SOURCE",
    "BuildOnce",
    "available",
    "enabled",
    "failure",
    "has_avx512",
    "library",
    "n_threads",
    "pointer",
    "run_parallel",
    "set_enabled",
]
