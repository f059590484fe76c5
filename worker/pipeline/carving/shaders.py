"""GLSL 4.30 compute shaders of the carving kernels (their NumPy twin, operation for operation, is
:mod:`worker.pipeline.carving.kernels_numpy`; its docstring states the maths).

One 1-D dispatch enumerates voxels ``base + r·step_r + p·step_p + q·step_q`` (``q`` fastest) so
that the same kernel runs over a slice or the whole grid; invocation ``n`` is
``gl_GlobalInvocationID.x + offset`` (the host splits large dispatches into chunks of at most
65,535 work groups: a larger count silently does nothing on some drivers).

Buffers: occupancy bits (voxel ``(i·Y + j)·Z + k``, bit ``n & 31`` of word ``n >> 5``), depth maps
as float bits (``atomicMin`` on the bits of non-negative floats orders them as floats), images
packed ``B | G << 8 | R << 16`` per pixel, carve flags (bits), listed bits (the voxels put in
a work list this sweep), counters; the camera rows
(:func:`~worker.pipeline.carving.views.camera_table`, 7 ``vec4`` each) in a uniform block.

Written for SIMD execution (llvmpipe runs 8 invocations per AVX2 lane group): loops over views
and bins have uniform bounds and indices, so per-invocation arrays are indexed statically; the
linear histogram binning adds ``max(0, 1 − |pos − b|)`` to every bin ``b`` rather than
scattering into two. The exception is the colour test's loop over pairs of views: it runs over the
``n`` views that see the voxel, packed (per-invocation bounds), which on llvmpipe costs far less
than masking all ``V(V − 1)/2`` pairs.
"""

from __future__ import annotations

from worker.pipeline.carving.sweep import MAX_FOOTPRINT, SIGNATURE_KEYS, SIGNATURE_MIX, SIGNATURE_SEEDS

LOCAL_SIZE = 64

_HEADER = """
#version 430
layout(local_size_x = @LOCAL@) in;
#define NV @NV@
#define NB @NB@
#define NH (3 * NB)
#define MAXF @MAXF@
#define NCAM @NCAM@
@DEFINES@

layout(std430, binding = 0) buffer Occ { uint occ[]; };
layout(std430, binding = 1) buffer DepthStart { uint dstart[]; };
layout(std430, binding = 2) buffer DepthInc { uint dinc[]; };
layout(std430, binding = 3) buffer Listed { uint listed[]; };
layout(std140, binding = 0) uniform CamBlock { vec4 camv[NCAM * 7]; };
layout(std430, binding = 4) buffer Flags { uint flags[]; };
layout(std430, binding = 5) buffer Counts { uint counts[]; };
layout(std430, binding = 6) buffer Out { float outv[]; };
layout(std430, binding = 7) readonly buffer Img { uint img[]; };
layout(std430, binding = 8) buffer Work { uint work[]; };
layout(std430, binding = 9) buffer Sig { uint sig[]; };
layout(std430, binding = 10) buffer Tested { uint tested[]; };

// the work buffer: three indirect dispatch commands (x, y, z), the three list lengths, the lists
// (A: the slice's solid surface voxels; B: its surface after carving; C: those of A to test)
#define LOCAL @LOCAL@
#define WORK_CMD_A 0
#define WORK_CMD_B 3
#define WORK_CMD_C 6
#define WORK_NA 9
#define WORK_NB 10
#define WORK_NC 11
#define WORK_LIST_A 12
#define WORK_LIST_B (12 + @LISTCAP@)
#define WORK_LIST_C (12 + 2 * @LISTCAP@)

uniform ivec3 dims;
uniform vec3 origin;
uniform float vsize;
uniform int W;
uniform int H;
uniform float near;
uniform float halfs;
uniform ivec3 base;
uniform ivec3 step_r;
uniform ivec3 step_p;
uniform ivec3 step_q;
uniform int np_;
uniform int nq;
uniform uint total;
uniform uint offset;

bool invocation_voxel(out ivec3 c) {
    uint n = gl_GlobalInvocationID.x + offset;
    c = ivec3(0);
    if (n >= total) return false;
    int ni = int(n);
    int q = ni % nq;
    int rest = ni / nq;
    int p = rest % np_;
    int r = rest / np_;
    c = base + step_r * r + step_p * p + step_q * q;
    return true;
}

// row k of camera v (views.camera_table layout)
float cam(int v, int k) { return camv[v * 7 + k / 4][k % 4]; }

uint vindex(ivec3 c) { return uint((c.x * dims.y + c.y) * dims.z + c.z); }

ivec3 voxel_of(uint i) {
    int n = int(i);
    return ivec3(n / (dims.y * dims.z), (n / dims.z) % dims.y, n % dims.z);
}

bool flagged(ivec3 c) {
    if (any(lessThan(c, ivec3(0))) || any(greaterThanEqual(c, dims))) return false;
    uint i = vindex(c);
    return ((flags[i >> 5] >> (i & 31u)) & 1u) != 0u;
}

bool occupied(ivec3 c) {
    if (any(lessThan(c, ivec3(0))) || any(greaterThanEqual(c, dims))) return false;
    uint i = vindex(c);
    return ((occ[i >> 5] >> (i & 31u)) & 1u) != 0u;
}

// bit 2a: the +a neighbour is solid; bit 2a+1: the -a neighbour is solid (outside = empty)
uint neighbours(ivec3 c) {
    uint m = 0u;
    for (int a = 0; a < 3; ++a) {
        ivec3 e = ivec3(0);
        e[a] = 1;
        if (occupied(c + e)) m |= 1u << uint(2 * a);
        if (occupied(c - e)) m |= 1u << uint(2 * a + 1);
    }
    return m;
}

bool is_surface(uint nb6) { return nb6 != 63u; }

// whether camera v can see the voxel at X through an exposed face (one facing the camera whose
// neighbour is empty); when not, every ray to it crosses a solid neighbour first
bool faces_open(int v, vec3 X, uint nb6) {
    for (int a = 0; a < 3; ++a) {
        precise float d = cam(v, 22 + a) - X[a];
        if (d > halfs && (nb6 & (1u << uint(2 * a))) == 0u) return true;
        if (d < -halfs && (nb6 & (1u << uint(2 * a + 1))) == 0u) return true;
    }
    return false;
}

vec3 centre(ivec3 c) {
    precise vec3 X = origin + vec3(c) * vsize;
    return X;
}

// pinhole + RADIAL distortion; false when z <= near
bool project(int v, vec3 X, out vec2 uv, out float z) {
    precise float px = cam(v, 0) * X.x + cam(v, 1) * X.y + cam(v, 2) * X.z + cam(v, 9);
    precise float py = cam(v, 3) * X.x + cam(v, 4) * X.y + cam(v, 5) * X.z + cam(v, 10);
    precise float pz = cam(v, 6) * X.x + cam(v, 7) * X.y + cam(v, 8) * X.z + cam(v, 11);
    z = pz;
    uv = vec2(0.0);
    if (!(pz > near)) return false;
    precise float xn = px / pz;
    precise float yn = py / pz;
    precise float r2 = xn * xn + yn * yn;
    precise float d = 1.0 + cam(v, 15) * r2 + cam(v, 16) * r2 * r2;
    precise float fd = cam(v, 12) * d;
    precise float u = fd * xn + cam(v, 13);
    precise float w = fd * yn + cam(v, 14);
    uv = vec2(u, w);
    return true;
}

int centre_pixel(float u) { return int(floor(u + 0.5)); }

void pixel_range(float u, float h, int size, out int lo, out int hi) {
    precise float a = u - h;
    precise float b = u + h;
    lo = int(ceil(a));
    hi = int(floor(b));
    if (hi < lo) { lo = centre_pixel(u); hi = lo; }
    lo = max(lo, 0);
    hi = min(hi, size - 1);
}
"""

_SPLAT = """
uniform float ksplat;

// splat the surface voxel c (neighbour bits nb6) into the depth maps bound as dinc
void splat_voxel(ivec3 c, uint nb6) {
    vec3 X = centre(c);
    for (int v = 0; v < NCAM; ++v) {
        if (!faces_open(v, X, nb6)) continue;
        vec2 uv; float z;
        if (!project(v, X, uv, z)) continue;
        precise float h = ksplat * cam(v, 12) / z;
        int x0, x1, y0, y1;
        pixel_range(uv.x, h, W, x0, x1);
        pixel_range(uv.y, h, H, y0, y1);
        uint zb = floatBitsToUint(z);
        uint b = uint(v) * uint(W * H);
        for (int y = y0; y <= y1; ++y) {
            for (int x = x0; x <= x1; ++x) {
                uint q = b + uint(y * W + x);
#ifdef ATOMIC_ONLY
                atomicMin(dinc[q], zb);
#else
                if (dinc[q] > zb) atomicMin(dinc[q], zb);
#endif
            }
        }
    }
}
"""

_SPLAT_RANGE = """
void main() {
    ivec3 c;
    if (!invocation_voxel(c)) return;
    if (!occupied(c)) return;
    uint nb6 = neighbours(c);
    if (is_surface(nb6)) splat_voxel(c, nb6);
}
"""

_SPLAT_LIST = """
// over list B (indirect dispatch): the surface voxels of the slice after carving (and those a
// later pass over the slice carved, passed over)
void main() {
    uint n = gl_GlobalInvocationID.x;
    if (n >= work[WORK_NB]) return;
    ivec3 c = voxel_of(work[WORK_LIST_B + n]);
    if (occupied(c)) splat_voxel(c, neighbours(c));
}
"""

_COMPACT = """
// list A <- the solid surface voxels of the enumerated range (a slice), each marked in the
// listed bits; resets list B
void main() {
    if (gl_GlobalInvocationID.x + offset == 0u) { work[WORK_NB] = 0u; work[WORK_CMD_B] = 0u; }
    ivec3 c;
    if (!invocation_voxel(c)) return;
    if (!occupied(c) || !is_surface(neighbours(c))) return;
    uint v = vindex(c);
    atomicOr(listed[v >> 5], 1u << (v & 31u));
    uint i = atomicAdd(work[WORK_NA], 1u);
    work[WORK_LIST_A + i] = v;
    atomicMax(work[WORK_CMD_A], (i + uint(LOCAL)) / uint(LOCAL));
}
"""

_COMPACT_ROWS = """
uniform int nchunks;

// the occupancy bits of the voxels n .. n + 31 in memory order (bit b: voxel n + b; 0 past the end)
uint run_bits(uint n) {
    uint nwords = (uint(dims.x * dims.y * dims.z) + 31u) >> 5;
    uint w = n >> 5;
    uint s = n & 31u;
    uint lo = w < nwords ? occ[w] : 0u;
    if (s == 0u) return lo;
    uint hi = w + 1u < nwords ? occ[w + 1u] : 0u;
    return (lo >> s) | (hi << (32u - s));
}

// the bits of the run of the row through c along z (the same z range as c's run; 0 outside the grid)
uint row_bits(ivec3 c, uint valid) {
    if (any(lessThan(c, ivec3(0))) || any(greaterThanEqual(c, dims))) return 0u;
    return run_bits(vindex(c)) & valid;
}

// compact (the same list A) for a slice across x or y, one invocation per run of up to 32
// voxels along z, which lie in consecutive bits: the surface is found with bit operations on
// the run and its four neighbour rows, and the run's surface voxels are appended together
void main() {
    if (gl_GlobalInvocationID.x + offset == 0u) { work[WORK_NB] = 0u; work[WORK_CMD_B] = 0u; }
    uint n = gl_GlobalInvocationID.x + offset;
    if (n >= total) return;
    ivec3 c = base + step_p * (int(n) / nchunks);
    c.z = (int(n) % nchunks) * 32;
    int len = min(32, dims.z - c.z);
    uint valid = len == 32 ? 0xFFFFFFFFu : (1u << uint(len)) - 1u;
    uint i0 = vindex(c);
    uint s = run_bits(i0) & valid;
    if (s == 0u) return;
    uint zm = (s << 1) | (occupied(c - ivec3(0, 0, 1)) ? 1u : 0u);
    uint zp = (s >> 1) | (occupied(c + ivec3(0, 0, len)) ? 1u << uint(len - 1) : 0u);
    uint inner = zm & zp;
    inner &= row_bits(c + ivec3(1, 0, 0), valid) & row_bits(c - ivec3(1, 0, 0), valid);
    inner &= row_bits(c + ivec3(0, 1, 0), valid) & row_bits(c - ivec3(0, 1, 0), valid);
    uint surf = s & ~inner;
    if (surf == 0u) return;
    uint cnt = uint(bitCount(surf));
    uint w = i0 >> 5, sh = i0 & 31u;
    atomicOr(listed[w], surf << sh);
    if (sh != 0u && (surf >> (32u - sh)) != 0u) atomicOr(listed[w + 1u], surf >> (32u - sh));
    uint at = atomicAdd(work[WORK_NA], cnt);
    uint k = at;
    while (surf != 0u) {
        work[WORK_LIST_A + k] = i0 + uint(findLSB(surf));
        k += 1u;
        surf &= surf - 1u;
    }
    atomicMax(work[WORK_CMD_A], (at + cnt - 1u + uint(LOCAL)) / uint(LOCAL));
}
"""

_APPLY = """
uniform int axis;
uniform int first;

void append_b(uint v) {
    uint k = atomicAdd(work[WORK_NB], 1u);
    work[WORK_LIST_B + k] = v;
    atomicMax(work[WORK_CMD_B], (k + uint(LOCAL)) / uint(LOCAL));
}

void append_c(uint v) {
    uint k = atomicAdd(work[WORK_NC], 1u);
    work[WORK_LIST_C + k] = v;
    atomicMax(work[WORK_CMD_C], (k + uint(LOCAL)) / uint(LOCAL));
}

// over list A (indirect dispatch, list C empty): carve the flagged voxels and put the solid
// surface voxels of the slice left into list B. A kept voxel of A stays on the surface (in B
// already after the slice's first pass); a solid voxel not in A had six solid neighbours, and
// joins the surface when one in the slice is carved now (its neighbours in the other slices are
// not carved in this slice's step): the carved voxel's unflagged solid in-slice neighbours join
// B, and list C (the next pass's voxels), once each (claimed through the listed bits, A's set)
void main() {
    uint id = gl_GlobalInvocationID.x;
    if (id >= work[WORK_NA]) return;
    uint i = work[WORK_LIST_A + id];
    uint bit = 1u << (i & 31u);
    if ((flags[i >> 5] & bit) == 0u) {
        if (first != 0) append_b(i);
        return;
    }
    atomicAnd(occ[i >> 5], ~bit);
    ivec3 c = voxel_of(i);
    for (int a = 0; a < 3; ++a) {
        if (a == axis) continue;
        for (int s = -1; s <= 1; s += 2) {
            ivec3 n = c;
            n[a] += s;
            if (any(lessThan(n, ivec3(0))) || any(greaterThanEqual(n, dims))) continue;
            uint j = vindex(n);
            uint nbit = 1u << (j & 31u);
            if ((flags[j >> 5] & nbit) != 0u || (occ[j >> 5] & nbit) == 0u) continue;
            if ((atomicOr(listed[j >> 5], nbit) & nbit) == 0u) {
                append_b(j);
                append_c(j);
            }
        }
    }
}
"""

_TALLY = """
uniform int slot;

// after the test of a pass: the slice's counts of surface voxels visited and tested grow by
// lists A and C; list C emptied (one work group, one invocation)
void main() {
    if (gl_LocalInvocationIndex != 0u) return;
    counts[3 * slot] += work[WORK_NA];
    counts[3 * slot + 2] += work[WORK_NC];
    work[WORK_NC] = 0u;
    work[WORK_CMD_C] = 0u;
}
"""

_PROMOTE = """
// over list C (indirect dispatch): copied into list A (the next pass's voxels)
void main() {
    uint id = gl_GlobalInvocationID.x;
    if (id >= work[WORK_NC]) return;
    work[WORK_LIST_A + id] = work[WORK_LIST_C + id];
}
"""

_ADVANCE = """
uniform int carry;

// after a pass: list A <- list C when carry (promoted), else emptied; list C emptied (one work
// group, one invocation)
void main() {
    if (gl_LocalInvocationIndex != 0u) return;
    work[WORK_NA] = carry != 0 ? work[WORK_NC] : 0u;
    work[WORK_CMD_A] = carry != 0 ? work[WORK_CMD_C] : 0u;
    work[WORK_NC] = 0u;
    work[WORK_CMD_C] = 0u;
}
"""

_HIST = """
uniform float kfoot;
uniform float dtol;
uniform float inv255;
uniform int axis;
uniform int dir;
uniform float plane;
uniform int min_pixels;
uniform int sat;

float depth_at(bool inc, uint q) { return uintBitsToFloat(inc ? dinc[q] : dstart[q]); }

// the sweep's depth map for view v: D_inc when the camera is on the swept side of the slice
bool use_inc(int v) {
    precise float s = (cam(v, 22 + axis) - plane) * float(dir);
    return s < 0.0;
}

// the footprint of the voxel at X in view v: false when the view cannot see the voxel (face
// test, behind the camera, centre pixel outside the image or occluded); else the sampled pixel
// range (x0..x1 by sx, y0..y1 by sy) and the depth below which a pixel is occluded
bool footprint(int v, vec3 X, uint nb6, bool inc, out ivec4 box, out ivec2 stride, out float zlim) {
    box = ivec4(0, -1, 0, -1);
    stride = ivec2(1);
    zlim = 0.0;
    if (!faces_open(v, X, nb6)) return false;
    vec2 uv; float z;
    if (!project(v, X, uv, z)) return false;
    int px = centre_pixel(uv.x), py = centre_pixel(uv.y);
    if (px < 0 || py < 0 || px >= W || py >= H) return false;
    precise float zl = z - dtol;
    zlim = zl;
    if (depth_at(inc, uint(v) * uint(W * H) + uint(py * W + px)) < zl) return false;
    precise float hs = kfoot * cam(v, 12) / z;
    int x0, x1, y0, y1;
    pixel_range(uv.x, hs, W, x0, x1);
    pixel_range(uv.y, hs, H, y0, y1);
    box = ivec4(x0, x1, y0, y1);
    stride = ivec2((x1 - x0 + MAXF) / MAXF, (y1 - y0 + MAXF) / MAXF);
    return true;
}

// footprint histogram of the voxel at X in view v (not normalised), its mean colour (BGR,
// 0-1) and its clipped channels (bit ch: a pixel's byte >= sat, or 1 after the gain; sat 256:
// never); the pixel count, 0 unseen
int view_histogram(int v, vec3 X, uint nb6, bool inc, out float h[NH], out vec3 mean, out uint clip) {
    for (int b = 0; b < NH; ++b) h[b] = 0.0;
    mean = vec3(0.0);
    clip = 0u;
    ivec4 box; ivec2 st; float zlim;
    if (!footprint(v, X, nb6, inc, box, st, zlim)) return 0;
    int x0 = box.x, x1 = box.y, y0 = box.z, y1 = box.w, sx = st.x, sy = st.y;
    uint base_px = uint(v) * uint(W * H);
    int cnt = 0;
    float nbf = float(NB);
    precise vec3 csum = vec3(0.0);
    ivec3 top = ivec3(0);
    vec3 gain = vec3(cam(v, 19), cam(v, 20), cam(v, 21));
    for (int y = y0; y <= y1; y += sy) {
        for (int x = x0; x <= x1; x += sx) {
            uint q = base_px + uint(y * W + x);
            if (depth_at(inc, q) < zlim) continue;
            uint p = img[q];
            for (int ch = 0; ch < 3; ++ch) {
                int lev = int((p >> uint(8 * ch)) & 255u);
                top[ch] = max(top[ch], lev);
                precise float col = min(float(lev) * inv255 * gain[ch], 1.0);
                precise float cs = csum[ch] + col;
                csum[ch] = cs;
                precise float pos = clamp(col * nbf - 0.5, 0.0, nbf - 1.0);
                for (int b = 0; b < NB; ++b) {
                    precise float wgt = max(0.0, 1.0 - abs(pos - float(b)));
                    precise float acc = h[ch * NB + b] + wgt;
                    h[ch * NB + b] = acc;
                }
            }
            cnt += 1;
        }
    }
    precise vec3 m = csum / float(max(cnt, 1));
    mean = m;
    // clipped: the footprint's brightest byte (col grows with the byte, so it reaches 1 there first)
    clip = 0u;
    if (sat <= 255) {
        for (int ch = 0; ch < 3; ++ch) {
            precise float col = min(float(top[ch]) * inv255 * gain[ch], 1.0);
            if (top[ch] >= sat || col >= 1.0) clip |= 1u << uint(ch);
        }
    }
    return cnt;
}

// the sampled footprint pixels of the voxel at X that view v sees, as bits (sample row jy,
// column jx: bit 8 jy + jx of the 64), 0 when the view does not see the voxel: with the
// footprint's position, fixed for a voxel and view, they decide its histogram and mean colour
uvec2 view_mask(int v, vec3 X, uint nb6, bool inc) {
    ivec4 box; ivec2 st; float zlim;
    uvec2 m = uvec2(0u);
    if (!footprint(v, X, nb6, inc, box, st, zlim)) return m;
    uint base_px = uint(v) * uint(W * H);
    int jy = 0;
    for (int y = box.z; y <= box.w; y += st.y) {
        int jx = 0;
        for (int x = box.x; x <= box.y; x += st.x) {
            if (!(depth_at(inc, base_px + uint(y * W + x)) < zlim)) {
                int bit = jy * MAXF + jx;
                if (bit < 32) m.x |= 1u << uint(bit); else m.y |= 1u << uint(bit - 32);
            }
            jx += 1;
        }
        jy += 1;
    }
    return m;
}

uint sig_mix(uint x) {
    x ^= x >> 16;
    x *= SIG_MIX_0;
    x ^= x >> 15;
    x *= SIG_MIX_1;
    x ^= x >> 16;
    return x;
}

// the 64-bit signature of what the views see of the voxel: each view's mask, in view order,
// XORed into the state, stirred by three Feistel rounds (a bijection of the 64 bits: one view's
// change always changes the signature)
uvec2 signature(vec3 X, uint nb6) {
    uvec2 h = uvec2(SIG_SEED_0, SIG_SEED_1);
    for (int v = 0; v < NV; ++v) {
        uvec2 m = view_mask(v, X, nb6, use_inc(v));
        uint a = h.x ^ m.x;
        uint b = h.y ^ m.y;
        a += sig_mix(b ^ SIG_KEY_0);
        b ^= sig_mix(a ^ SIG_KEY_1);
        a += sig_mix(b ^ SIG_KEY_2);
        h = uvec2(a, b);
    }
    return h;
}

void normalise(inout float h[NH]) {
    precise float m = 0.0;
    for (int b = 0; b < NH; ++b) m = m + h[b];
    m = m / float(NH);
    precise float ss = 0.0;
    for (int b = 0; b < NH; ++b) {
        precise float c = h[b] - m;
        h[b] = c;
        ss = ss + c * c;
    }
    precise float nrm = sqrt(ss);
    for (int b = 0; b < NH; ++b) {
        precise float q = h[b] / nrm;
        h[b] = nrm > 1e-20 ? q : 0.0;
    }
}
"""

_TEST = """
uniform float corr;
uniform float partner;
uniform float minfrac;
uniform float ctol;
uniform float cfloor;
uniform float cslope;
uniform int min_views;
uniform int slot;

// over list C (indirect dispatch): the surface voxels of the slice to test
void main() {
    uint id = gl_GlobalInvocationID.x;
    if (id >= work[WORK_NC]) return;
    ivec3 c = voxel_of(work[WORK_LIST_C + id]);
    uint nb6 = neighbours(c);
    vec3 X = centre(c);
    // the seeing views' normalised histograms and mean colours, packed in view order (n of them)
    float hs[NV * NH];
    vec3 ms[NV];
    uint cl[NV];
    int n = 0;
    for (int v = 0; v < NV; ++v) {
        float h[NH];
        vec3 m;
        uint clip;
        int cnt = view_histogram(v, X, nb6, use_inc(v), h, m, clip);
        if (cnt < min_pixels) continue;
        normalise(h);
        for (int b = 0; b < NH; ++b) hs[n * NH + b] = h[b];
        ms[n] = m;
        cl[n] = clip;
        n += 1;
    }
    if (n < min_views) return;
    precise float needf = ceil(partner * float(n - 1));
    int need = int(needf);
    precise float lim = minfrac * float(n);
    // pairs of seeing views only; row i's count agree[i] is final once row i is done, so the
    // verdict is known as soon as the consistent views reach lim or can no longer reach it
    int agree[NV];
    for (int i = 0; i < NV; ++i) agree[i] = 0;
    int good = 0;
    for (int i = 0; i < n; ++i) {
        float hi[NH];
        for (int b = 0; b < NH; ++b) hi[b] = hs[i * NH + b];
        bvec3 ci = bvec3(uvec3(cl[i]) & uvec3(1u, 2u, 4u));
        for (int j = i + 1; j < n; ++j) {
            precise float r = 0.0;
            for (int b = 0; b < NH; ++b) r = r + hi[b] * hs[j * NH + b];
            if (r < corr) continue;
            precise vec3 d = ms[i] - ms[j];
            // the threshold at the pair's brightness (ctol everywhere when the scaling is off)
            vec3 mx = max(ms[i], ms[j]);
            precise float lvl = cfloor + cslope * max(max(mx.x, mx.y), mx.z);
            vec3 tol = vec3(min(ctol, lvl));
            bool same;
            if ((cl[i] | cl[j]) == 0u) {
                same = all(lessThanEqual(abs(d), tol));
            } else {  // m_i - m_j <= tol unless j is clipped there (it may be higher), and vice versa
                bvec3 cj = bvec3(uvec3(cl[j]) & uvec3(1u, 2u, 4u));
                bvec3 up = bvec3(uvec3(lessThanEqual(d, tol)) | uvec3(cj));
                bvec3 down = bvec3(uvec3(lessThanEqual(-d, tol)) | uvec3(ci));
                same = all(up) && all(down);
            }
            if (same) { agree[i] += 1; agree[j] += 1; }
        }
        if (agree[i] >= need) good += 1;
        if (float(good) >= lim) return;
        if (float(good + n - 1 - i) < lim) break;
    }
    if (float(good) >= lim) return;
    uint i = vindex(c);
    atomicOr(flags[i >> 5], 1u << (i & 31u));
    atomicAdd(counts[3 * slot + 1], 1u);
}
"""

_SCREEN = """
uniform int skip;

// over list A (indirect dispatch): list C <- the voxels to test. With skip, a voxel whose
// signature equals the one stored at its last test (its tested bit set) is passed over (the
// same inputs give the same verdict: kept, as it is still solid); the others get their new
// signature stored. Without skip, all of list A, and no signature written.
void main() {
    uint id = gl_GlobalInvocationID.x;
    if (id >= work[WORK_NA]) return;
    uint i = work[WORK_LIST_A + id];
    if (skip != 0) {
        ivec3 c = voxel_of(i);
        uvec2 h = signature(centre(c), neighbours(c));
        uint bit = 1u << (i & 31u);
        if ((tested[i >> 5] & bit) != 0u && sig[2u * i] == h.x && sig[2u * i + 1u] == h.y) return;
        sig[2u * i] = h.x;
        sig[2u * i + 1u] = h.y;
        atomicOr(tested[i >> 5], bit);
    }
    uint k = atomicAdd(work[WORK_NC], 1u);
    work[WORK_LIST_C + k] = i;
    atomicMax(work[WORK_CMD_C], (k + uint(LOCAL)) / uint(LOCAL));
}
"""

_SILHOUETTE = """
uniform int block;

// masks: one byte per pixel (0 = background), packed four to a uint, view-major; flags holds
// per block of block^3 voxels a bit set of the views to test (ceil(NCAM / 32) words per block)
void main() {
    ivec3 c;
    if (!invocation_voxel(c)) return;
    if (!occupied(c)) return;
    ivec3 bc = c / block;
    ivec3 nbk = (dims + block - 1) / block;
    int words = (NCAM + 31) / 32;
    int bw = ((bc.x * nbk.y + bc.y) * nbk.z + bc.z) * words;
    vec3 X = centre(c);
    for (int v = 0; v < NCAM; ++v) {
        if (((flags[bw + v / 32] >> uint(v % 32)) & 1u) == 0u) continue;
        vec2 uv; float z;
        if (!project(v, X, uv, z)) continue;
        int px = centre_pixel(uv.x), py = centre_pixel(uv.y);
        if (px < 0 || py < 0 || px >= W || py >= H) continue;
        uint q = uint(v) * uint(W * H) + uint(py * W + px);
        if (((img[q >> 2] >> (8u * (q & 3u))) & 255u) == 0u) {
            uint i = vindex(c);
            atomicAnd(occ[i >> 5], ~(1u << (i & 31u)));
            atomicAdd(counts[0], 1u);
            return;
        }
    }
}
"""

_DEBUG_PROJECT = """
// out[(n * NCAM + v) * 4 + (u, v, z, ok)] for every enumerated voxel n
void main() {
    ivec3 c;
    if (!invocation_voxel(c)) return;
    uint n = gl_GlobalInvocationID.x + offset;
    vec3 X = centre(c);
    for (int v = 0; v < NCAM; ++v) {
        vec2 uv; float z;
        bool ok = project(v, X, uv, z);
        uint o = (n * uint(NCAM) + uint(v)) * 4u;
        outv[o] = uv.x; outv[o + 1u] = uv.y; outv[o + 2u] = z; outv[o + 3u] = ok ? 1.0 : 0.0;
    }
}
"""

_DEBUG_HIST = """
// out[(n * NV + v) * (NH + 5) + b]: normalised histogram, mean colour (3), clipped channels
// (bits), then the pixel count (solid surface voxels only; zeros elsewhere)
void main() {
    ivec3 c;
    if (!invocation_voxel(c)) return;
    uint n = gl_GlobalInvocationID.x + offset;
    uint nb6 = neighbours(c);
    bool live = occupied(c) && is_surface(nb6);
    vec3 X = centre(c);
    for (int v = 0; v < NV; ++v) {
        float h[NH];
        vec3 m = vec3(0.0);
        uint clip = 0u;
        int cnt = live ? view_histogram(v, X, nb6, use_inc(v), h, m, clip) : 0;
        normalise(h);
        uint o = (n * uint(NV) + uint(v)) * uint(NH + 5);
        for (int b = 0; b < NH; ++b) outv[o + uint(b)] = cnt > 0 ? h[b] : 0.0;
        for (int ch = 0; ch < 3; ++ch) outv[o + uint(NH + ch)] = cnt > 0 ? m[ch] : 0.0;
        outv[o + uint(NH + 3)] = cnt > 0 ? float(clip) : 0.0;
        outv[o + uint(NH + 4)] = float(cnt);
    }
}
"""

KERNELS: dict[str, tuple[str, ...]] = {
    "splat_range": (_SPLAT, _SPLAT_RANGE),
    "splat_list": (_SPLAT, _SPLAT_LIST),
    "compact": (_COMPACT,),
    "compact_rows": (_COMPACT_ROWS,),
    "screen": (_HIST, _SCREEN),
    "test": (_HIST, _TEST),
    "apply": (_APPLY,),
    "tally": (_TALLY,),
    "promote": (_PROMOTE,),
    "advance": (_ADVANCE,),
    "silhouette": (_SILHOUETTE,),
    "debug_project": (_DEBUG_PROJECT,),
    "debug_hist": (_HIST, _DEBUG_HIST),
}


def source(
    kernel: str, nv: int, nb: int, list_capacity: int, ncam: int | None = None, atomic_only: bool = False
) -> str:
    """The GLSL source of ``kernel`` for ``nv`` colour-test views, ``nb`` bins per channel, work
    lists of ``list_capacity`` voxels, and ``ncam`` cameras in the camera block (default ``nv``;
    the silhouette kernel's own count). ``atomic_only``: the splats update a depth pixel by
    ``atomicMin`` alone, without reading it first to skip the atomic when it would not lower
    it (the same depths either way; faster on llvmpipe, where a read costs about what the atomic
    costs, while a GPU gains by skipping most atomics)."""
    head = _HEADER
    values = {
        "LOCAL": LOCAL_SIZE,
        "NV": nv,
        "NB": nb,
        "MAXF": MAX_FOOTPRINT,
        "NCAM": ncam or nv,
        "LISTCAP": list_capacity,
        "DEFINES": "\n".join(
            [f"#define SIG_SEED_{i} {x:#010x}u" for i, x in enumerate(SIGNATURE_SEEDS)]
            + [f"#define SIG_KEY_{i} {x:#010x}u" for i, x in enumerate(SIGNATURE_KEYS)]
            + [f"#define SIG_MIX_{i} {x:#010x}u" for i, x in enumerate(SIGNATURE_MIX)]
            + (["#define ATOMIC_ONLY"] if atomic_only else [])
        ),
    }
    for key, value in values.items():
        head = head.replace(f"@{key}@", str(value))
    return head + "".join(KERNELS[kernel])
