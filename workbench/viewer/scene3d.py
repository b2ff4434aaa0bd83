"""The 3-D scene: RGB-coloured point cloud, reference camera frustum with the clickable image plane,
gripper pose, predicted action chunk(s) against the demonstrated trajectory (polylines), world axes
and table, and the depth cells the clicked patch attends to. The cloud starts in its RGB colours
(``/world/points``); with the Attention tab's *Attention on the point cloud* (off by default) it is
drawn in attention colours instead (``/world/attention_cloud``): each point the weight of the depth
cell its pixel lies in, for the highlighted block/head, through the colour map and scale of that
tab (``attention.highlight``), whose colour bar and legend sit under the box.

While a live rollout is shown (its own layer, ``/live``: ``rollout_panel``), the recorded episode's
nodes are hidden (:meth:`ScenePanel.show_recorded`), so the scene shows one table and one gripper;
they come back as they were when the live layer goes. Drawing goes on meanwhile: what a node should
show is kept (``_want``) and applied when the recorded scene is shown again.

Clicks on the image plane become pixels (``picking.pixel_from_ray``) and go to the attention panel
(query patch) or the support panel (box corners), depending on the click mode.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from stereopatch.core.geometry import pixel_to_cell, valid_depth
from stereopatch.data.pointcloud import observation_points

from .. import imaging
from ..episodes import xyz_dims
from . import attention
from .panel import Panel
from .picking import camera_view, image_plane, pixel_from_ray, quat_wxyz_from_matrix

if TYPE_CHECKING:
    from .context import PanelContext
    from .state import ViewState

PLANE_DEPTH = 0.12  # metres in front of the reference camera where the clickable image sits
# the overview camera, shifted to its right so that the table sits in the free space left of the
# (wide) control column
OVERVIEW_POSITION = (0.62 + 0.17, -0.78 + 0.14, 0.72)
OVERVIEW_LOOK_AT = (-0.03 + 0.17, 0.0 + 0.14, 0.06)
PRED = (255, 120, 0)
DEMO = (0, 170, 60)
COMP = (150, 60, 220)
CLOUD_NODE = "/world/attention_cloud"


def add_shared_scene(scene: Any) -> None:
    """World axes and the table (same for every client), lit by the default lights only.

    viser's default image-based lighting (an HDR environment map) is switched off: on machines
    without a GPU the browser renders WebGL in software, where preparing that map stalls the first
    frame of every page by 8-12 s; the scene's flat boxes, lines and points gain nothing from it."""
    scene.configure_environment_map(None)
    scene.set_up_direction("+z")
    scene.add_frame("/world", show_axes=True, axes_length=0.08, axes_radius=0.003)
    scene.add_grid("/world/table", width=0.6, height=0.4, plane="xy", cell_size=0.05, section_size=0.1,
                   position=(-0.025, 0.0, 0.0005), plane_color=(235, 228, 215), plane_opacity=0.6)


def _polyline(points: np.ndarray) -> np.ndarray:
    """``(N, 3)`` points -> ``(N - 1, 2, 3)`` segments."""
    p = np.asarray(points, np.float32)
    return np.stack([p[:-1], p[1:]], axis=1) if len(p) > 1 else np.zeros((0, 2, 3), np.float32)


class ScenePanel(Panel):
    parts = frozenset({"frame", "analysis", "patch", "compare"})
    during_playback = True

    def __init__(self, v: "PanelContext"):
        self.v = v
        sc, gui = v.scene, v.gui
        with gui.add_folder("3-D view"):
            self.look = gui.add_button("View through the reference camera")
            self.overview = gui.add_button("Overview of the table")
            self.stride = gui.add_slider("Point stride", min=1, max=8, step=1, initial_value=2)
            self.point_size = gui.add_slider("Point size (mm)", min=1.0, max=10.0, step=0.5, initial_value=3.0)
            self.show_att = gui.add_checkbox("Show attended depth cells", True)
            self.hint = gui.add_markdown("Click the RGB image on the camera's image plane to query a patch.")
        self.points = sc.add_point_cloud("/world/points", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                         point_size=0.003, point_shape="square", visible=False)
        self.cam = sc.add_frame("/world/camera", show_axes=True, axes_length=0.03, axes_radius=0.002)
        self.frustum = sc.add_line_segments("/world/camera/frustum", np.zeros((1, 2, 3), np.float32), (30, 30, 30),
                                            thickness=0.0015)
        self.image = sc.add_image("/world/camera/image", np.full((2, 2, 3), 200, np.uint8), 0.1, 0.05,
                                  format="jpeg")
        self.gripper = sc.add_frame("/world/gripper", show_axes=True, axes_length=0.04, axes_radius=0.003)
        self.fingers = [sc.add_box(f"/world/gripper/finger{i}", color=(90, 90, 90), dimensions=(0.01, 0.006, 0.03),
                                   position=(0.0, 0.0, 0.015)) for i in range(2)]
        self.demo_all = sc.add_line_segments("/world/actions/demo_episode", np.zeros((1, 2, 3), np.float32),
                                             (170, 220, 180), thickness=0.001)
        self.demo = sc.add_line_segments("/world/actions/demo_chunk", np.zeros((1, 2, 3), np.float32), DEMO,
                                         thickness=0.003)
        self.pred = sc.add_line_segments("/world/actions/pred_chunk", np.zeros((1, 2, 3), np.float32), PRED,
                                         thickness=0.003)
        self.pred_pts = sc.add_point_cloud("/world/actions/pred_points", np.zeros((1, 3), np.float32), PRED,
                                           point_size=0.008, point_shape="circle", visible=False)
        self.comp = sc.add_line_segments("/world/actions/compare_chunk", np.zeros((1, 2, 3), np.float32), COMP,
                                         thickness=0.003, visible=False)
        self.att = sc.add_point_cloud("/world/attention", np.zeros((1, 3), np.float32), (255, 0, 255),
                                      point_size=0.008, point_shape="circle", visible=False)
        self.att_cloud: Any = None  # the attention-coloured point cloud (None: not drawn)
        self._cloud_pts: tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]] | None = None  # points, v, u, hw
        self._cloud_stale = True  # the frame's points changed since att_cloud was made
        self._episode_actions: dict[str, np.ndarray] = {}
        self._camera = None
        self._recorded_shown = True  # False while a live run's layer is shown
        self._want: dict[int, bool] = {}  # id(node) -> whether it should show (recorded scene shown)
        self._vis_lock = threading.Lock()  # the render thread draws, the rollout panel's thread hides/shows
        self._recorded = [self.points, self.cam, self.gripper, self.demo_all, self.demo, self.pred, self.pred_pts,
                          self.comp, self.att]  # the frustum, image plane and fingers hide with their parent
        for h in self._recorded:
            self._want[id(h)] = bool(h.visible)

        @self.image.on_click
        def _(ev) -> None:
            self.on_image_click(np.asarray(ev.ray_origin), np.asarray(ev.ray_direction))

        @self.look.on_click
        def _(ev) -> None:
            self.look_through(ev.client or v.client)

        @self.overview.on_click
        def _(ev) -> None:
            c = ev.client or v.client
            with c.atomic():
                c.camera.fov = 0.75
                c.camera.position = OVERVIEW_POSITION
                c.camera.look_at = OVERVIEW_LOOK_AT
                c.camera.up_direction = (0.0, 0.0, 1.0)

        @self.stride.on_update
        def _(_) -> None:
            v.request("frame")

        @self.point_size.on_update
        def _(_) -> None:
            self.points.point_size = float(self.point_size.value) / 1000.0
            if self.att_cloud is not None:
                self.att_cloud.point_size = self.points.point_size

        @self.show_att.on_update
        def _(_) -> None:
            v.request("patch")

    # -- interaction -----------------------------------------------------------------------------

    def look_through(self, client: Any) -> None:
        """Put the viewer camera at the reference camera, looking along its optical axis."""
        cam = self._camera
        if cam is None:
            return
        view = camera_view(cam)
        with client.atomic():
            client.camera.fov = float(view["fov"])
            client.camera.position = tuple(view["position"])
            client.camera.look_at = tuple(view["look_at"])
            client.camera.up_direction = tuple(view["up"])

    def on_image_click(self, origin: np.ndarray, direction: np.ndarray) -> None:
        cam = self._camera
        if cam is None:
            return
        px = pixel_from_ray(origin, direction, cam, PLANE_DEPTH)
        if px is None:
            return
        self.v.support.on_pixel(px) if self.v.state.click_mode == "support" else self.v.attention.on_pixel(px)

    # -- the recorded scene and a live run ----------------------------------------------------------

    def _vis(self, h: Any, on: bool) -> None:
        """Node ``h`` should show ``on`` (it does while the recorded scene is shown)."""
        on = bool(on)
        with self._vis_lock:
            self._want[id(h)] = on
            shown = on and self._recorded_shown
            if bool(h.visible) != shown:
                h.visible = shown

    def show_recorded(self, shown: bool) -> None:
        """Show (True) or hide (False) every node of the recorded episode: point cloud (RGB or
        attention), camera, gripper, chunks, attended cells. Hidden while a live run's layer is
        shown; shown again, each node is as the drawing meanwhile left it."""
        shown = bool(shown)
        with self._vis_lock:
            if shown == self._recorded_shown:
                return
            self._recorded_shown = shown
            for h in self._recorded + ([self.att_cloud] if self.att_cloud is not None else []):
                want = self._want.get(id(h), True) and shown
                if bool(h.visible) != want:
                    h.visible = want

    @property
    def recorded_shown(self) -> bool:
        return self._recorded_shown

    # -- drawing ---------------------------------------------------------------------------------

    def _actions(self, eid: str) -> np.ndarray | None:
        if eid not in self._episode_actions:
            ep = self.v.session.episode(eid)
            self._episode_actions[eid] = ep.array("action") if "action" in ep.keys else None
        return self._episode_actions[eid]

    def update(self, v: "PanelContext", part: str, st: "ViewState") -> None:
        obs = v.obs
        if obs is None:
            return
        ep = v.session.episode(st.episode)
        dims = xyz_dims(ep.manifest.get("action_names"))
        if part == "frame":
            self._draw_frame(obs, ep, st, dims)
        elif part == "analysis":
            self._draw_chunk(self.pred, v.analysis, dims, self.pred_pts)
        elif part == "compare":
            if st.compare and st.compare != st.policy:
                a = v.compare.analysis
                self._draw_chunk(self.comp, a, dims)
            else:
                self._vis(self.comp, False)
        elif part == "patch":
            self._draw_attention(v, st)
            grid = v.grid()
            if obs.camera is not None and grid is not None:
                self.image.image = imaging.patch_grid(obs.rgb, grid, scale=2, highlight=st.patch, box=st.box)

    def _draw_frame(self, obs: Any, ep: Any, st: "ViewState", dims: list[int] | None) -> None:
        cam = obs.camera
        self._camera = cam
        if cam is None:
            self._vis(self.points, False)
            self.image.visible = self.frustum.visible = False
            self._cloud_pts, self._cloud_stale = None, True
            self.hint.content = "This episode is **uncalibrated**: no point cloud and no clickable image plane."
        else:
            stride = int(self.stride.value)
            pts, cols = observation_points(obs, stride=stride)
            self.points.points = pts if len(pts) else np.zeros((1, 3), np.float32)
            self.points.colors = cols if len(cols) else np.zeros((1, 3), np.uint8)
            self._vis(self.points, len(pts) > 0 and self.att_cloud is None)
            # the pixel of every point (observation_points keeps the valid pixels of the strided grid,
            # row-major): the attention colours look their cells up from it
            vs, us = np.nonzero(valid_depth(np.asarray(obs.depth)[::stride, ::stride]))
            self._cloud_pts = (pts, vs * stride, us * stride, tuple(np.asarray(obs.depth).shape[:2]))
            self._cloud_stale = True
            T = cam.T_world_from_cam
            self.cam.wxyz = quat_wxyz_from_matrix(T[:3, :3])
            self.cam.position = T[:3, 3]
            plane = image_plane(cam, PLANE_DEPTH)
            c = plane["corners"]
            segs = [np.stack([np.zeros(3), k]) for k in c] + [np.stack([c[i], c[(i + 1) % 4]]) for i in range(4)]
            self.frustum.points = np.asarray(segs, np.float32)
            self.frustum.visible = True
            grid = self.v.grid()
            if "patch" not in self.v.render_parts:  # else the patch part draws it with the highlight
                self.image.image = imaging.patch_grid(obs.rgb, grid, scale=2) if grid else obs.rgb
            self.image.render_width = plane["width"]
            self.image.render_height = plane["height"]
            self.image.position = plane["center"]
            self.image.visible = True
            self.hint.content = "Click the RGB image on the camera's image plane to query a patch."
        s = np.asarray(obs.state, np.float64)
        if len(s) >= 3:
            self.gripper.position = s[:3]
            self._vis(self.gripper, True)
            w = float(s[3]) if len(s) >= 4 else 0.04
            for i, f in enumerate(self.fingers):
                f.position = (0.0, (-1) ** i * max(w, 0.0) / 2, 0.015)
        else:
            self._vis(self.gripper, False)
        acts = self._actions(st.episode)
        if dims is not None and acts is not None and len(acts):
            xyz = acts[:, dims]
            self.demo_all.points = _polyline(xyz) if len(xyz) > 1 else np.zeros((1, 2, 3), np.float32)
            chunk = self.v.session.policy_entry(st.policy).info.get("chunk", 10) if st.policy else 10
            seg = xyz[st.frame:st.frame + int(chunk or 10)]
            self.demo.points = _polyline(seg) if len(seg) > 1 else np.zeros((1, 2, 3), np.float32)
            self._vis(self.demo, True)
            self._vis(self.demo_all, True)
        else:
            self._vis(self.demo, False)
            self._vis(self.demo_all, False)

    def _draw_chunk(self, handle: Any, analysis: Any, dims: list[int] | None, pts: Any = None) -> None:
        if analysis is None or dims is None:
            self._vis(handle, False)
            if pts is not None:
                self._vis(pts, False)
            return
        xyz = np.asarray(analysis.actions)[:, dims]
        handle.points = _polyline(xyz) if len(xyz) > 1 else np.zeros((1, 2, 3), np.float32)
        self._vis(handle, True)
        if pts is not None:
            pts.points = xyz.astype(np.float32)
            pts.colors = np.tile(np.array(PRED, np.uint8), (len(xyz), 1))
            self._vis(pts, True)

    def _draw_attention(self, v: "PanelContext", st: "ViewState") -> None:
        self._draw_cloud(v, st)
        a = v.analysis
        if (a is None or a.attention is None or st.patch is None or not a.attention.has_points
                or not self.show_att.value):
            self._vis(self.att, False)
            return
        b = a.attention
        block = min(st.attn_block, b.blocks - 1)
        head = None if st.attn_head is None else min(st.attn_head, b.heads - 1)
        ap = b.points(st.patch[0], st.patch[1], block, head)
        if len(ap.points) == 0:
            self._vis(self.att, False)
            return
        w = ap.weights / max(float(ap.weights.max()), 1e-12)
        # the most attended cells only (near-uniform attention would otherwise cover the point cloud)
        top = max(5, len(w) // 20)
        keep = np.zeros(len(w), bool)
        keep[np.argsort(-w)[:top]] = True
        cols = imaging.colormap(w[keep][None, :], 0.0, 1.0, "magma")[0]
        self.att.points = ap.points[keep]
        self.att.colors = cols
        self._vis(self.att, bool(keep.any()))

    def _draw_cloud(self, v: "PanelContext", st: "ViewState") -> None:
        """The point cloud in the colours of the highlighted attention, or the RGB cloud again."""
        hl = attention.highlight(v, st) if st.attn_cloud else None
        if hl is None or self._cloud_pts is None or not len(self._cloud_pts[0]):
            self._remove_cloud()
            return
        pts, vs, us, hw = self._cloud_pts
        rows, cols = attention.pixel_cells(vs, us, hw, hl.grid)
        colors = hl.colors(hl.weights[rows, cols])
        if self.att_cloud is None or self._cloud_stale:  # new points: one message with points and colours
            with self._vis_lock:
                self.att_cloud = self.v.scene.add_point_cloud(CLOUD_NODE, pts, colors, point_shape="square",
                                                              point_size=self.points.point_size,
                                                              visible=self._recorded_shown)
                self._want[id(self.att_cloud)] = True
            self._cloud_stale = False
        else:
            self.att_cloud.colors = colors
        self._vis(self.points, False)

    def _remove_cloud(self) -> None:
        with self._vis_lock:
            cloud, self.att_cloud = self.att_cloud, None
            if cloud is not None:
                self._want.pop(id(cloud), None)
        if cloud is not None:
            cloud.remove()
        self._vis(self.points, self._cloud_pts is not None and len(self._cloud_pts[0]) > 0)

    def empty(self, v: "PanelContext") -> None:
        self._remove_cloud()
        for h in (self.points, self.pred, self.pred_pts, self.comp, self.att, self.demo, self.demo_all):
            self._vis(h, False)

    def patch_of(self, px: tuple[float, float], grid: tuple[int, int]) -> tuple[int, int]:
        obs = self.v.obs
        r, c = pixel_to_cell(px[0], px[1], obs.rgb.shape[:2], grid)
        return int(r), int(c)
