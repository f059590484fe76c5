"""The colour stage's per-view kernels on the GPU: OpenGL 4.3 core through moderngl, headless
EGL (Mesa's llvmpipe on a CPU, the vendor's driver on a GPU). The NumPy reference, which gives
the same result, is :mod:`worker.pipeline.colour_np`; the method is described in
:mod:`worker.pipeline.colour`.

Per view the mesh's depth map is rendered (the vertex shader applies the RADIAL camera model,
the fragment keeps the camera-frame depth) into its band of rows of a depth atlas, and the frame
is uploaded into its layer of a texture array. Views are sampled in batches (up to ``_BATCH``, as
many as the atlas holds): one compute dispatch, one invocation per vertex, which loads the
vertex and its sums once, loops over the batch's views in order (visibility tests, weighted
colour sample, insertion in the vertex's top-K list) and stores the sums once. On llvmpipe the
per-view buffer loads and stores were most of the time; the sums are those of one dispatch per
view (same float32 additions in the same order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from worker.pipeline.colmap_io import CameraModel, ImagePose
from worker.pipeline.colour_np import Sums, box_corners, near_plane
from worker.pipeline.configs.colour import ColourConfig
from worker.pipeline.runner import StageError

_VERTEX_SHADER = """
#version 430
in vec3 in_pos;
uniform mat3 R;          // cam_from_world rotation
uniform vec3 t;          // cam_from_world translation (mesh re-centred)
uniform vec3 intr;       // f, cx, cy (OpenCV pixel convention)
uniform vec2 dist;       // k1, k2
uniform vec2 size;       // width, height
uniform vec2 near_far;
out float z_cam;
void main() {
    vec3 p = R * in_pos + t;
    z_cam = p.z;
    float d = 1.0;
    if (p.z > near_far.x) {
        vec2 xy = p.xy / p.z;
        float r2 = dot(xy, xy);
        d = 1.0 + dist.x * r2 + dist.y * r2 * r2;
    }
    // Pixel u = f d x + cx is centred at u: NDC x = 2 (u + 0.5) / W - 1, likewise y, so that
    // texel (u, v) of the target is pixel (u, v) of the image. Written in clip coordinates
    // (w = z) so that clipping and interpolation stay perspective-correct.
    vec2 uv_z = intr.x * d * p.xy + (intr.yz + 0.5) * p.z;
    float n = near_far.x, f = near_far.y;
    gl_Position = vec4(2.0 * uv_z / size - p.z, p.z * (f + n) / (f - n) - 2.0 * f * n / (f - n), p.z);
}
"""

_FRAGMENT_SHADER = """
#version 430
in float z_cam;
out float depth;
void main() { depth = z_cam; }
"""

_LOCAL_SIZE = 128

_BATCH = 32
"""Most views one compute dispatch samples (uniform array length)."""

_BATCH_PIXELS = 16_000_000
"""Most image pixels of one batch (its depth atlas, depth buffer and frame array: 11 bytes a
pixel), so that large frames make smaller batches."""

_SAMPLE_SHADER = """
#version 430
layout(local_size_x = %(local)d) in;
layout(std430, binding = 0) readonly buffer Pos { float pos[]; };   // V * 3, re-centred world
layout(std430, binding = 1) readonly buffer Nrm { float nrm[]; };   // V * 3
layout(std430, binding = 2) buffer SumW { float sum_w[]; };         // V
layout(std430, binding = 3) buffer SumC { float sum_c[]; };         // V * 3, BGR
layout(std430, binding = 4) buffer TopW { float top_w[]; };         // V * K, decreasing
layout(std430, binding = 5) buffer TopI { int top_i[]; };           // V * K, view slot, -1 none
layout(std430, binding = 6) buffer Seen { int seen[]; };            // V
layout(std430, binding = 7) readonly buffer Lists { int lists[]; };  // per work group: count, B views
const int K = %(k)d;
const int B = %(batch)d;
uniform sampler2DArray frame;  // BGR, bilinear; layer v: view v of the batch
uniform sampler2D depth;       // camera-frame depth of the nearest surface, 0 = none; rows
                               // [v H, (v + 1) H): view v of the batch
uniform mat3 R[B];             // cam_from_world rotations
uniform vec3 t[B];             // cam_from_world translations (mesh re-centred)
uniform vec3 eye[B];           // camera centres (re-centred)
uniform vec3 intr[B];          // f, cx, cy
uniform vec2 dist[B];          // k1, k2
uniform vec3 gain[B];
uniform int first_slot;        // slot of view 0 of the batch
uniform vec2 size;             // width, height (every view of the batch)
uniform float border;
uniform float min_cos;
uniform float tolerance;
uniform int edge_margin;       // < 0: no edge test
uniform float angle_power;
uniform float distance_power;
uniform uint n_vertices;
void main() {
    uint g = gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
    uint i = g * %(local)du + gl_LocalInvocationID.x;
    if (i >= n_vertices) return;
    vec3 X = vec3(pos[3u * i], pos[3u * i + 1u], pos[3u * i + 2u]);
    vec3 N = vec3(nrm[3u * i], nrm[3u * i + 1u], nrm[3u * i + 2u]);
    uint list = g * uint(B + 1);
    int count = lists[list];  // the batch's views that may face some vertex of the work group
    // The vertex's sums, loaded at its first sample of the batch and stored once at the end
    // (added in view order, as one dispatch per view would).
    bool loaded = false;
    float sw = 0.0;
    vec3 sc = vec3(0.0);
    int sn = 0;
    float tw[K];
    int ti[K];
    ivec2 top = ivec2(size) - 1;
    for (int m = 0; m < count; m++) {
        int v = lists[list + 1u + uint(m)];
        vec3 to_eye = eye[v] - X;
        float d = length(to_eye);
        float c = dot(N, to_eye) / d;
        if (!(c >= min_cos)) continue;
        vec3 p = R[v] * X + t[v];
        if (p.z <= 0.0) continue;
        vec2 xy = p.xy / p.z;
        float r2 = dot(xy, xy);
        vec2 uv = intr[v].x * (1.0 + dist[v].x * r2 + dist[v].y * r2 * r2) * xy + intr[v].yz;
        if (uv.x < border || uv.y < border || uv.x > size.x - 1.0 - border || uv.y > size.y - 1.0 - border) continue;
        ivec2 row = ivec2(0, v * int(size.y));
        float z = texelFetch(depth, ivec2(floor(uv + 0.5)) + row, 0).r;
        float slope = p.z / intr[v].x * sqrt(max(1.0 - c * c, 0.0)) / c;  // depth change over one pixel
        if (z > 0.0 && p.z > z + tolerance + slope) continue;  // occluded
        if (edge_margin >= 0) {  // the bilinear footprint, grown by edge_margin, lies on this surface
            ivec2 base = ivec2(floor(uv));
            float limit = p.z + tolerance + float(edge_margin + 2) * slope;
            bool edge = false;
            for (int dy = -edge_margin; dy <= edge_margin + 1 && !edge; dy++) {
                for (int dx = -edge_margin; dx <= edge_margin + 1; dx++) {
                    float zn = texelFetch(depth, clamp(base + ivec2(dx, dy), ivec2(0), top) + row, 0).r;
                    if (zn <= 0.0 || zn > limit) {
                        edge = true;
                        break;
                    }
                }
            }
            if (edge) continue;
        }
        if (!loaded) {
            loaded = true;
            sw = sum_w[i];
            sc = vec3(sum_c[3u * i], sum_c[3u * i + 1u], sum_c[3u * i + 2u]);
            sn = seen[i];
            for (int k = 0; k < K; k++) {
                tw[k] = top_w[i * uint(K) + uint(k)];
                ti[k] = top_i[i * uint(K) + uint(k)];
            }
        }
        vec3 colour = texture(frame, vec3((uv + 0.5) / size, float(v))).rgb * 255.0 * gain[v];
        float w = pow(c, angle_power) * pow(d, -distance_power);
        sw += w;
        sc += w * colour;
        sn += 1;
        float cw = w;
        int ci = first_slot + v;
        for (int k = 0; k < K; k++) {  // insert into the vertex's top-K list
            if (cw > tw[k]) {
                float pw = tw[k];
                int pi = ti[k];
                tw[k] = cw;
                ti[k] = ci;
                cw = pw;
                ci = pi;
            }
        }
    }
    if (!loaded) return;
    sum_w[i] = sw;
    sum_c[3u * i] = sc.x;
    sum_c[3u * i + 1u] = sc.y;
    sum_c[3u * i + 2u] = sc.z;
    seen[i] = sn;
    for (int k = 0; k < K; k++) {
        top_w[i * uint(K) + uint(k)] = tw[k];
        top_i[i * uint(K) + uint(k)] = ti[k];
    }
}
"""


def work_group_order(vertices: NDArray[np.float64], normals: NDArray[np.float64]) -> NDArray[np.int64]:
    """(V,) order in which the sampler stores the vertices: by normal direction (4 × 4 cells on
    each face of the cube of directions), then along a Morton curve (32³ cells of the box), so
    that the vertices of a work group lie close together and face the same way (see
    :class:`GroupBounds`)."""
    n = np.asarray(normals, np.float64)
    axis = np.argmax(np.abs(n), axis=1)
    rows = np.arange(len(n))
    major = n[rows, axis]
    face = 2 * axis + (major < 0)
    other = (
        np.stack([n[rows, (axis + 1) % 3], n[rows, (axis + 2) % 3]], axis=1) / np.maximum(np.abs(major), 1e-12)[:, None]
    )
    uv = np.clip(((other + 1.0) * 2.0).astype(np.int64), 0, 3)
    direction = (face * 4 + uv[:, 0]) * 4 + uv[:, 1]
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    cell = np.clip(((vertices - lo) / np.maximum(hi - lo, 1e-12) * 32).astype(np.int64), 0, 31)
    morton = np.zeros(len(n), np.int64)
    for bit in range(5):
        for k in range(3):
            morton |= ((cell[:, k] >> bit) & 1) << (3 * bit + k)
    return np.argsort(direction * (1 << 15) + morton, kind="stable")


@dataclass(frozen=True)
class GroupBounds:
    """Bounds of each work group's vertices (consecutive runs of ``size``): a bounding sphere and
    a cone of normals, so that the views none of them faces are skipped for the whole group (on
    llvmpipe a shader runs every instruction of its loop for a vector of vertices, whatever their
    branches; only the loop's trip count saves work)."""

    centre: NDArray[np.float64]
    """(G, 3) centre of each group's box."""
    radius: NDArray[np.float64]
    """(G,) largest distance of a vertex to the centre."""
    axis: NDArray[np.float64]
    """(G, 3) unit mean normal (0 when the normals cancel)."""
    spread: NDArray[np.float64]
    """(G,) largest angle (radians) between the axis and a vertex normal (π without an axis)."""

    @staticmethod
    def of(points: NDArray[np.float64], normals: NDArray[np.float64], size: int) -> GroupBounds:
        """Bounds of the groups of (V, 3) ``points`` with (V, 3) unit ``normals``."""
        starts = np.arange(0, len(points), size)
        centre = 0.5 * (np.minimum.reduceat(points, starts, axis=0) + np.maximum.reduceat(points, starts, axis=0))
        member = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(points))))
        radius = np.maximum.reduceat(np.linalg.norm(points - centre[member], axis=1), starts)
        total = np.add.reduceat(normals, starts, axis=0)
        length = np.linalg.norm(total, axis=1)
        axis = np.where(length[:, None] > 1e-9, total / np.maximum(length, 1e-300)[:, None], 0.0)
        cos = np.minimum.reduceat(np.einsum("ij,ij->i", normals, axis[member]), starts)
        spread = np.where(length > 1e-9, np.arccos(np.clip(cos, -1.0, 1.0)), np.pi)
        return GroupBounds(centre, radius, axis, spread)

    def may_face(self, eyes: NDArray[np.float64], min_cos: float) -> NDArray[np.bool_]:
        """(G, E) whether some vertex of each group may face each of the (E, 3) camera centres
        at ``cos θ ≥ min_cos``. The angle between a vertex's normal and its direction to the
        camera is at least the axis's angle to the centre's direction, less the spread and the
        angle the sphere subtends (triangle inequality on the sphere of directions); a margin of
        10⁻³ rad covers float32 rounding in the shader."""
        to_eye = eyes[None, :, :] - self.centre[:, None, :]  # (G, E, 3)
        d = np.linalg.norm(to_eye, axis=2)
        cos_axis = np.einsum("gk,gek->ge", self.axis, to_eye) / np.maximum(d, 1e-300)
        inside = d <= self.radius[:, None]
        subtended = np.where(inside, np.pi, np.arcsin(np.minimum(self.radius[:, None] / np.maximum(d, 1e-300), 1.0)))
        bound = np.arccos(np.clip(cos_axis, -1.0, 1.0)) - self.spread[:, None] - subtended
        return np.asarray(bound <= np.arccos(min_cos) + 1e-3)


def _set(prog: Any, name: str, value: Any) -> None:
    """Set a uniform when the linker kept it (unused uniforms are optimised away)."""
    if name in prog:
        prog[name].value = value


class GLSampler:
    """Per-view depth maps and per-vertex colour accumulation on the GPU (OpenGL 4.3 core,
    headless EGL through moderngl: Mesa's llvmpipe on a CPU, the vendor's driver on a GPU).

    ``depth_vertices``/``depth_faces``: the mesh the depth maps are rendered from (both sides of
    every face drawn); ``vertices`` (V, 3) and unit ``normals`` (V, 3): the points coloured.
    World coordinates are re-centred on the coloured points before they become float32."""

    def __init__(
        self,
        depth_vertices: NDArray[np.float64],
        depth_faces: NDArray[np.integer],
        vertices: NDArray[np.float64],
        normals: NDArray[np.float64],
        contributors: int,
    ) -> None:
        import moderngl

        try:
            self.ctx = moderngl.create_standalone_context(backend="egl", require=430)  # type: ignore[arg-type]
        except Exception as e:  # no EGL / GL 4.3 driver
            raise StageError(f"cannot create a headless OpenGL 4.3 context (EGL): {e}") from e
        self.mgl = moderngl
        self.centre = vertices.mean(axis=0)
        self.n, self.k = len(vertices), contributors
        self.corners = box_corners(depth_vertices)
        self.raster = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        vbo = self.ctx.buffer((depth_vertices - self.centre).astype("f4").tobytes())
        ibo = self.ctx.buffer(np.ascontiguousarray(depth_faces, dtype="i4").tobytes())
        self.vao = self.ctx.vertex_array(self.raster, [(vbo, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
        self.sampler = self.ctx.compute_shader(
            _SAMPLE_SHADER % {"local": _LOCAL_SIZE, "k": contributors, "batch": _BATCH}
        )
        n = self.n
        self.order = work_group_order(vertices, normals)
        pos, nrm = vertices[self.order] - self.centre, np.asarray(normals, np.float64)[self.order]
        self.groups = GroupBounds.of(pos, nrm, _LOCAL_SIZE)
        self.buffers = [
            self.ctx.buffer(pos.astype("f4").tobytes()),
            self.ctx.buffer(nrm.astype("f4").tobytes()),
            self.ctx.buffer(np.zeros(n, "f4").tobytes()),
            self.ctx.buffer(np.zeros(3 * n, "f4").tobytes()),
            self.ctx.buffer(np.zeros(n * contributors, "f4").tobytes()),
            self.ctx.buffer(np.full(n * contributors, -1, "i4").tobytes()),
            self.ctx.buffer(np.zeros(n, "i4").tobytes()),
            self.ctx.buffer(reserve=4 * len(self.groups.centre) * (_BATCH + 1)),
        ]
        self.max_size = int(self.ctx.info["GL_MAX_TEXTURE_SIZE"])
        self._targets: dict[tuple[int, int], tuple[Any, Any, Any, int]] = {}
        self._size: tuple[int, int] | None = None
        """Image size of the views waiting in the batch."""
        self._pending: list[tuple[int, CameraModel, ImagePose, NDArray[np.float64]]] = []
        """(slot, camera, pose, gain) of the views rendered and uploaded, not yet sampled."""
        self._params: tuple[float, float, int, float, float] | None = None
        self._tolerance = 0.0

    def _target(self, size: tuple[int, int]) -> tuple[Any, Any, Any, int]:
        """(framebuffer, depth atlas, frame array, capacity) for images of ``size``: the depth
        maps of a batch stacked vertically in one (capacity H, W) float32 texture, the frames as
        the layers of a (W, H, capacity) RGB8 texture array."""
        if size not in self._targets:
            w, h = size
            capacity = max(1, min(_BATCH, self.max_size // h, _BATCH_PIXELS // (w * h)))
            atlas = (w, h * capacity)
            depth = self.ctx.texture(atlas, 1, dtype="f4")
            depth.filter = (self.mgl.NEAREST, self.mgl.NEAREST)
            fbo = self.ctx.framebuffer(color_attachments=[depth], depth_attachment=self.ctx.depth_renderbuffer(atlas))
            frame = self.ctx.texture_array((w, h, capacity), 3, dtype="f1", alignment=1)
            frame.filter = (self.mgl.LINEAR, self.mgl.LINEAR)
            frame.repeat_x = frame.repeat_y = False
            self._targets[size] = (fbo, depth, frame, capacity)
        return self._targets[size]

    def _camera_uniforms(self, prog: Any, camera: CameraModel, pose: ImagePose) -> None:
        f, cx, cy, k1, k2 = (float(x) for x in camera.params)
        if "R" in prog:
            prog["R"].write(np.asarray(pose.R, dtype="f4").T.tobytes())  # GLSL matrices are column-major
        _set(prog, "t", tuple(float(x) for x in (pose.R @ self.centre + pose.t)))
        _set(prog, "intr", (f, cx, cy))
        _set(prog, "dist", (k1, k2))
        _set(prog, "size", (float(camera.width), float(camera.height)))

    def _render_into(self, layer: int, camera: CameraModel, pose: ImagePose) -> tuple[int, int, int, int]:
        """Render the view's depth map into rows ``[layer H, (layer + 1) H)`` of its size's depth
        atlas; returns that viewport (x, y, W, H)."""
        size = (camera.width, camera.height)
        fbo, _depth, _frame, _capacity = self._target(size)
        z = self.corners @ pose.R[2] + pose.t[2]
        near = near_plane(self.corners, pose)
        self._camera_uniforms(self.raster, camera, pose)
        _set(self.raster, "near_far", (near, max(float(z.max()) * 1.5, 2.0 * near)))
        viewport = (0, layer * camera.height, camera.width, camera.height)
        fbo.use()
        self.ctx.viewport = viewport
        self.ctx.scissor = viewport  # clipping keeps triangles inside; the scissor makes sure
        self.ctx.enable(self.mgl.DEPTH_TEST)
        self.ctx.disable(self.mgl.CULL_FACE)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=viewport)
        self.vao.render(self.mgl.TRIANGLES)
        self.ctx.scissor = None
        return viewport

    def _start_view(self, camera: CameraModel) -> int:
        """The batch layer of a new view of ``camera``'s size (sampling the batch first when it
        is full or its views have another size)."""
        size = (camera.width, camera.height)
        if self._pending and (size != self._size or len(self._pending) >= self._target(size)[3]):
            self._flush()
        self._size = size
        return len(self._pending)

    def depth_map(self, camera: CameraModel, pose: ImagePose) -> NDArray[np.float32]:
        """(H, W) float32 depth map of a view (``inf`` where there is no surface), read back."""
        layer = self._start_view(camera)
        viewport = self._render_into(layer, camera, pose)
        fbo = self._target((camera.width, camera.height))[0]
        d = np.frombuffer(fbo.read(viewport=viewport, components=1, dtype="f4"), dtype=np.float32)
        d = d.reshape(camera.height, camera.width)
        return np.where(d > 0, d, np.float32(np.inf))

    def add_view(
        self,
        slot: int,
        image: NDArray[np.uint8],
        camera: CameraModel,
        pose: ImagePose,
        gain: NDArray[np.float64],
        tolerance: float,
        cfg: ColourConfig,
    ) -> None:
        """Render the view's depth map and upload its BGR ``image`` into the batch; when the
        batch is full, one compute dispatch adds the colour samples (``image`` times ``gain``)
        of all its views to every vertex (one invocation per vertex, views in slot order).
        :meth:`results` samples the last, partial batch."""
        params = (
            float(cfg.border),
            float(max(cfg.min_cos, 1e-6)),
            int(cfg.edge_margin) if cfg.edge_test else -1,
            float(cfg.angle_power),
            float(cfg.distance_power),
        )
        if self._pending and (params, tolerance) != (self._params, self._tolerance):
            self._flush()
        self._params, self._tolerance = params, float(tolerance)
        layer = self._start_view(camera)
        self._render_into(layer, camera, pose)
        frame = self._target((camera.width, camera.height))[2]
        frame.write(np.ascontiguousarray(image).tobytes(), viewport=(0, 0, layer, camera.width, camera.height, 1))
        self._pending.append((slot, camera, pose, np.asarray(gain, np.float64)))

    def _flush(self) -> None:
        """Sample the views waiting in the batch (one dispatch), in slot order."""
        if not self._pending or self._size is None or self._params is None:
            self._pending = []
            return
        prog: Any = self.sampler
        _fbo, depth, frame, _capacity = self._target(self._size)
        nb = len(self._pending)
        pad = _BATCH - nb
        views = [(cam, pose, gain) for _slot, cam, pose, gain in self._pending]
        rot = np.stack([pose.R.T for _c, pose, _g in views] + [np.eye(3)] * pad)  # column-major
        trans = np.stack([pose.R @ self.centre + pose.t for _c, pose, _g in views] + [np.zeros(3)] * pad)
        eye = np.stack([pose.center - self.centre for _c, pose, _g in views] + [np.zeros(3)] * pad)
        intr = np.stack([np.asarray(cam.params[:3], np.float64) for cam, _p, _g in views] + [np.ones(3)] * pad)
        dist = np.stack([np.asarray(cam.params[3:5], np.float64) for cam, _p, _g in views] + [np.zeros(2)] * pad)
        gains = np.stack([gain for _c, _p, gain in views] + [np.ones(3)] * pad)
        for name, value in (("R", rot), ("t", trans), ("eye", eye), ("intr", intr), ("dist", dist), ("gain", gains)):
            if name in prog:  # the linker may shorten an array to the elements used
                prog[name].write(value[: prog[name].array_length].astype("f4").tobytes())
        border, min_cos, edge_margin, angle_power, distance_power = self._params
        lists = np.zeros((len(self.groups.centre), _BATCH + 1), np.int32)
        may_face = self.groups.may_face(eye[:nb], min_cos)  # (G, nb)
        lists[:, 0] = may_face.sum(axis=1)
        g, m = np.nonzero(may_face)  # row-major: each group's views in slot order
        lists[g, 1 + np.arange(len(g)) - np.repeat(np.cumsum(lists[:, 0]) - lists[:, 0], lists[:, 0])] = m
        self.buffers[7].write(lists.tobytes())
        frame.use(location=0)
        depth.use(location=1)
        _set(prog, "frame", 0)
        _set(prog, "depth", 1)
        _set(prog, "first_slot", int(self._pending[0][0]))
        _set(prog, "size", (float(self._size[0]), float(self._size[1])))
        _set(prog, "border", border)
        _set(prog, "min_cos", min_cos)
        _set(prog, "tolerance", self._tolerance)
        _set(prog, "edge_margin", edge_margin)
        _set(prog, "angle_power", angle_power)
        _set(prog, "distance_power", distance_power)
        _set(prog, "n_vertices", int(self.n))
        for binding, buf in enumerate(self.buffers):
            buf.bind_to_storage_buffer(binding)
        groups = -(-self.n // _LOCAL_SIZE)
        gx = min(groups, 65_535)  # GL_MAX_COMPUTE_WORK_GROUP_COUNT: 65,535 per axis (llvmpipe)
        prog.run(gx, -(-groups // gx), 1)
        self.ctx.memory_barrier()
        self._pending = []

    def results(self) -> Sums:
        """The sums accumulated over the views added so far (read back from the GPU)."""
        self._flush()
        n, k = self.n, self.k

        def read(buf: Any, dtype: type, shape: tuple[int, ...]) -> NDArray[Any]:
            out: NDArray[Any] = np.empty(shape, dtype)
            out[self.order] = np.frombuffer(buf.read(), dtype).reshape(shape)  # back to the mesh's order
            return out

        return Sums(
            weight=read(self.buffers[2], np.float32, (n,)).astype(np.float64),
            colour=read(self.buffers[3], np.float32, (n, 3)).astype(np.float64),
            top_weight=read(self.buffers[4], np.float32, (n, k)),
            top_slot=read(self.buffers[5], np.int32, (n, k)),
            seen=read(self.buffers[6], np.int32, (n,)),
        )

    def release(self) -> None:
        """Free the GL context and its buffers."""
        self.ctx.release()
