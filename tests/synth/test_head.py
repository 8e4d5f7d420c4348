"""Full-head extras (eyes, inner mouth, hair, clothing, backdrop): renders read as a head, the parts stay
where anatomy puts them (checked by ray casting against the uncut skin), the jaw carries the lower
teeth rigidly like the chin, the openings are cut exactly, everything loads in Mitsuba, bad input
raises."""

import functools
import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from facejax.data import synthfaces as sf
from facejax.data.synthfaces import expressions as ex
from facejax.data.synthfaces import layout as L
from facejax.render import _mitsuba, camera, lighting, skin
from facejax.synth import head, scene_files

GRID = sf.topology.grid_for("5k")
ENV = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}
_face = jax.jit(sf.face)                 # one compile per uv shape: pad every query to one size
_albedo = jax.jit(sf.albedo)
_rig = jax.jit(ex.rig)


@pytest.fixture(scope="module")
def jaw():
    return sf.one_hot("jaw_open")


def _verts(ident, top, b=None, pad: int = 16384):
    uv = np.concatenate([top.uv, np.full((-len(top.uv) % pad, 2), 0.5, np.float32)])
    p = _face(ident, jnp.asarray(uv), jnp.zeros(sf.N_EXPRESSIONS) if b is None else b)
    return np.asarray(p, np.float64)[:len(top.uv)]


def _points(ident, fx, fy, b=None):
    """Skin points (n, 3) at canonical (fx, fy) mm."""
    uv = L.face_to_uv(np.ravel(fx), np.ravel(fy))
    return _verts(ident, sf.topology.Topology(uv, None), b)


@functools.lru_cache(maxsize=None)
def _face_region():
    """The uncut reference sheet: the 50k grid over the face (|fx| < 65, -80 < fy < 60 mm)."""
    g = sf.topology.grid_for("50k")
    fx, fy = L.uv_to_face(g.uv)
    keep = (np.abs(fx) < 65) & (fy > -80) & (fy < 60)
    faces = g.faces[keep[g.faces].all(1)]
    index = np.flatnonzero(keep)
    remap = np.full(len(g.uv), -1)
    remap[index] = np.arange(len(index))
    return sf.topology.Topology(g.uv[index], remap[faces])


@functools.lru_cache(maxsize=None)
def _open():
    return head.open_topology(GRID)


def _ply_vertices(path: str) -> np.ndarray:
    """Vertex positions (n, 3) of a binary PLY whose vertex properties are all float32, x y z first
    (what head writes), read here independently of head's writer."""
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode().splitlines()
    i = next(k for k, line in enumerate(lines) if line.startswith("element vertex"))
    n = int(lines[i].split()[-1])
    props = []
    for line in lines[i + 1:]:
        if not line.startswith("property float"):
            break
        props.append(line.split()[-1])
    assert props[:3] == ["x", "y", "z"]
    return np.frombuffer(data[end:end + 4 * len(props) * n], "<f4").reshape(n, len(props))[:, :3].astype(np.float64)


def _write_ply(path, verts, faces, uv) -> str:
    vert = np.empty(len(verts), dtype=[(k, "<f4") for k in "xyzuv"])
    for i, k in enumerate("xyz"):
        vert[k] = verts[:, i]
    vert["u"], vert["v"] = uv[:, 0], uv[:, 1]
    face = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, faces
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(verts)}\n"
              + "".join(f"property float {k}\n" for k in "xyzuv")
              + f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    with open(path, "wb") as fh:
        fh.write(header.encode() + vert.tobytes() + face.tobytes())
    return str(path)


# --------------------------------------------------------------------------------------- labels, API

def test_labels_cover_every_shape_and_match_the_renderer(ident0, jaw):
    assert head.LABEL_NAMES == ("background", "skin", "brows", "eyes", "inner_mouth", "hair", "clothing")
    if hasattr(skin, "LABEL_NAMES"):
        assert head.LABEL_NAMES == skin.LABEL_NAMES
    extras = head.scene(ident0, jaw)
    assert set(extras) <= set(head.LABELS)
    names = head.extra_labels(extras)
    expected = {"eyeball_left": "eyes", "cornea_right": "eyes", "eye_lining_left": "eyes", "teeth_lower": "inner_mouth",
                "mouth_cavity": "inner_mouth", "tongue": "inner_mouth", "hair": "hair", "shoulders": "clothing",
                "background": "background"}
    assert {k: names[k] for k in expected} == expected
    assert all(head.LABEL_NAMES[head.LABELS[k]] == v for k, v in names.items())
    # switches: each component adds exactly its own shapes
    assert set(head.scene(ident0, eyes=False, mouth=False, hair=False, shoulders=False)) == {"background"}
    assert set(head.scene(ident0, eyes=True, mouth=False, hair=False, shoulders=False, background=False)) == {
        f"{p}_{s}" for p in ("eyeball", "cornea", "eye_lining") for s in ("left", "right")}


def test_every_shape_loads_in_mitsuba_where_the_head_is(ident0, jaw):
    mi = _mitsuba.mi()
    extras = head.scene(ident0, jaw)
    for name, d in extras.items():
        shape = mi.load_dict(d)
        box = shape.bbox()
        lo, hi = np.asarray(box.min), np.asarray(box.max)
        if name != "background":
            assert np.all(lo > [-260, -560, -200]) and np.all(hi < [260, 200, 160]), name
        if d["type"] == "ply":
            v = _ply_vertices(d["filename"])
            np.testing.assert_allclose([v.min(0), v.max(0)], [lo, hi], atol=1e-3)
            if "lining" not in name:         # closed and facing outward, so no camera sees a back face
                m = trimesh.load(d["filename"], process=False)
                assert m.is_watertight and m.is_winding_consistent and m.volume > 0, name
    c = np.asarray(_rig(ident0).eye_centres)
    for k, side in enumerate(("left", "right")):     # a sphere of radius 12 at the rig's eye centre
        box = mi.load_dict(extras[f"eyeball_{side}"]).bbox()
        np.testing.assert_allclose(np.asarray(box.min), c[k] - 12.0, atol=1e-3)
        np.testing.assert_allclose(np.asarray(box.max), c[k] + 12.0, atol=1e-3)


def test_deterministic_and_seeded(ident0, jaw):
    a, b = head.scene(ident0, jaw), head.scene(ident0, jaw)
    assert {k: d.get("filename") for k, d in a.items()} == {k: d.get("filename") for k, d in b.items()}
    assert head.style(ident0) == head.style(ident0, seed=0)
    styles = {head.style(ident0, seed=s) for s in range(4)}
    assert len({s.hair_colour for s in styles}) == 4 and len({s.hair_length_mm for s in styles}) == 4
    other = head.style(sf.sample_identity(jax.random.PRNGKey(7)))
    assert other != head.style(ident0)
    for st in styles | {other}:
        assert all(0 <= c <= 1 for c in st.hair_colour + st.cloth_colour + st.backdrop_colour)
        assert 10 < st.hair_length_mm < 250
    # the iris is the identity's own colour, as in SynthFaceDB's albedo map
    np.testing.assert_allclose(head.style(ident0).iris_colour,
                               [0.06, 0.03, 0.015] + float(ident0["iris"]) * np.array([0.05, 0.12, 0.25]), rtol=1e-6)


# ---------------------------------------------------------------------------------------- geometry

def test_lower_teeth_move_rigidly_with_the_chin_upper_teeth_stay(ident0, jaw):
    closed, opened = head.mouth(ident0), head.mouth(ident0, jaw)
    lo0, lo1 = (_ply_vertices(m["teeth_lower"]["filename"]) for m in (closed, opened))
    up0, up1 = (_ply_vertices(m["teeth_upper"]["filename"]) for m in (closed, opened))
    np.testing.assert_allclose(up0, up1, atol=1e-4)
    assert lo1[:, 1].mean() < lo0[:, 1].mean() - 8.0                       # mm: the jaw drops them
    # independent reference: the chin (jaw skinning weight 1) moves rigidly; fit that motion (Kabsch)
    fx, fy = np.meshgrid(np.linspace(-15, 15, 7), np.linspace(-75, -58, 6))
    p0, p1 = _points(ident0, fx, fy), _points(ident0, fx, fy, jaw)
    m0, m1 = p0.mean(0), p1.mean(0)
    U, _, Vt = np.linalg.svd((p0 - m0).T @ (p1 - m1))
    R = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
    assert np.abs((p0 - m0) @ R.T + m1 - p1).max() < 0.05                   # the chin is rigid here
    np.testing.assert_allclose(lo1, (lo0 - m0) @ R.T + m1, atol=0.05)
    # the tongue rides along too; the cavity opens (its lower half drops)
    t0, t1 = (_ply_vertices(m["tongue"]["filename"]) for m in (closed, opened))
    np.testing.assert_allclose(t1, (t0 - m0) @ R.T + m1, atol=0.05)
    c0, c1 = (_ply_vertices(m["mouth_cavity"]["filename"]) for m in (closed, opened))
    assert c1[:, 1].min() < c0[:, 1].min() - 5.0 and abs(c1[:, 1].max() - c0[:, 1].max()) < 0.5


def test_hair_length_sets_extent_and_thickness(ident0):
    short, long = (_ply_vertices(head.hair(ident0, length_mm=n)["hair"]["filename"]) for n in (25.0, 180.0))
    assert long[:, 1].min() < short[:, 1].min() - 45.0                       # long hair comes further down
    low = long[long[:, 1] < long[:, 1].min() + 5.0]                          # ... and hangs clear of the neck
    assert np.abs(low[:, 0]).max() > float(ident0["neck_radius"]) + 15.0
    # crown: the shell stands thickness above the base head's top (15 + head_height) * height_scale... ~
    top = (15.0 + float(ident0["head_height"]))
    assert short[:, 1].max() - top == pytest.approx(4.0 + 0.05 * 25.0, abs=0.6)
    assert long[:, 1].max() - top == pytest.approx(4.0 + 0.05 * 180.0, abs=0.6)
    # the front hairline sits on the forehead, above the brows (fy ~ 44) and below the top of the skin
    front = short[(np.abs(short[:, 0]) < 10) & (short[:, 2] > 0)]
    brow = _points(ident0, [0.0], [50.0])[0]
    assert brow[1] < front[:, 1].min() < brow[1] + 40.0


@pytest.mark.parametrize("length", [25.0, 180.0])
def test_hair_covers_the_scalp_above_its_hairline(ident0, length):
    """Skin points 3-20 mm above the hairline, densely all along it (and above fy = 15, where long hair
    starts to hang free of the head), see the hair shell along their outward normals: no skin pokes
    through, not even where the hairline is steep (temples, behind the ears)."""
    mi = _mitsuba.mi()
    fx = np.repeat(np.linspace(-L.FX_MAX, L.FX_MAX, 561), 5)
    fy = head.hairline(fx, length) + np.tile([3.0, 5.0, 8.0, 12.0, 20.0], 561)
    keep = (fy > 15.0) & (fy < L.FY_MAX)
    fx, fy = fx[keep], fy[keep]
    h = 0.25                                     # normals by central differences of the surface (mm)
    p = _points(ident0, np.concatenate([fx, fx + h, fx - h, fx, fx]), np.concatenate([fy, fy, fy, fy + h, fy - h]))
    p, px, mx, py, my = np.split(p, 5)
    n = np.cross(px - mx, py - my)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert (np.sum(n * p, 1) > 0).mean() > 0.95                                  # outward
    shell = mi.load_dict({"type": "scene", **head.hair(ident0, length_mm=length)})
    si = shell.ray_intersect(mi.Ray3f(mi.Point3f((p + 0.01 * n).T), mi.Vector3f(n.T)))
    covered = np.asarray(si.is_valid())
    assert len(p) > 1000 and covered.all(), np.c_[fx, fy][~covered][:5]
    # thickness: the outer surface, found from 40 mm outside along the same normal
    out = shell.ray_intersect(mi.Ray3f(mi.Point3f((p + 40.0 * n).T), mi.Vector3f(-n.T)))
    t_out = 40.0 - np.asarray(out.t)
    assert (np.asarray(si.t) <= t_out + 1e-3).all()                               # the first hit is hair
    deep = fy - head.hairline(fx, length) > 11.0                                  # past the tapered edge
    assert np.median(t_out[deep]) == pytest.approx(4.0 + 0.05 * length, rel=0.15)  # the hair's thickness


def test_open_topology_cuts_exactly_the_lid_apertures_and_the_mouth_slit(ident0):
    top = _open()
    q = np.stack(L.uv_to_face(top.uv.astype(np.float64)), -1)
    tri = q[top.faces]
    cross = (tri[:, 1, 0] - tri[:, 0, 0]) * (tri[:, 2, 1] - tri[:, 0, 1]) - \
        (tri[:, 1, 1] - tri[:, 0, 1]) * (tri[:, 2, 0] - tri[:, 0, 0])
    assert (cross > 0).all()                                                 # winding kept, no slivers flipped
    # removed area = the analytic aperture and slit areas (quadrature of layout's own lid / lip lines)
    x = np.linspace(-L.EYE_HALF_WIDTH, L.EYE_HALF_WIDTH, 20001) + L.EYE[0]
    eye = np.trapezoid(np.asarray(L.lid_upper(x)) - np.asarray(L.lid_lower(x)), x)
    xm = np.linspace(-L.MOUTH_HALF_WIDTH, L.MOUTH_HALF_WIDTH, 20001)
    slit = np.trapezoid(2.0 * np.sqrt(np.clip(1 - (xm / L.MOUTH_HALF_WIDTH) ** 2, 0, 1)), xm)
    domain = 2 * L.FX_MAX * (L.FY_MAX - L.FY_MIN)
    assert 0.5 * cross.sum() == pytest.approx(domain - 2 * eye - slit, abs=0.02 * (2 * eye + slit))
    # nothing left inside, judged by layout's (jnp) lines at every centroid
    c = tri.mean(1)
    in_eye = (np.abs(np.abs(c[:, 0]) - L.EYE[0]) < L.EYE_HALF_WIDTH) & (c[:, 1] < np.asarray(L.lid_upper(c[:, 0]))) \
        & (c[:, 1] > np.asarray(L.lid_lower(c[:, 0])))
    assert not in_eye.any()
    # four boundaries: the sheet's outline, two apertures, the mouth
    from facejax.geometry import mesh
    assert len(mesh.boundary_loops(top.faces)) == 4
    # the renderer accepts it as a mesh (no zero-area faces, every vertex used)
    mesh.validate(_verts(ident0, top), top.faces)
    assert len(np.unique(top.faces)) == len(top.uv)


def _hits(shapes: dict, origins, dirs):
    mi = _mitsuba.mi()
    scene = mi.load_dict({"type": "scene", **shapes})
    si = scene.ray_intersect(mi.Ray3f(mi.Point3f(origins.T), mi.Vector3f(dirs.T)))
    t = np.where(np.asarray(si.is_valid()), np.asarray(si.t), np.inf)
    return t, np.asarray(si.uv).T


@pytest.mark.parametrize("expression", [None, "jaw_open"], ids=["neutral", "jaw_open"])
def test_parts_show_only_through_their_openings(tmp_path, ident0, expression):
    """Ray-cast the cut skin and all parts, with and without each part, from five views: wherever a part
    is the first surface hit, the ray crosses the *uncut* sheet inside that part's opening (eyes, mouth), or not on
    the face (hair: above the forehead or at the sides; clothing: at the bottom of the neck)."""
    b = None if expression is None else sf.one_hot(expression)
    top = _open()
    cut = {"skin": {"type": "ply",
                    "filename": _write_ply(tmp_path / "cut.ply", _verts(ident0, top, b), top.faces, top.uv)}}
    ref = _face_region()
    full = {"skin": {"type": "ply",
                     "filename": _write_ply(tmp_path / "full.ply", _verts(ident0, ref, b), ref.faces, ref.uv)}}
    extras = head.scene(ident0, b, background=False)
    groups = {"eyes": [k for k in extras if "eye" in k or "cornea" in k],
              "mouth": ["mouth_cavity", "teeth_upper", "teeth_lower", "tongue"], "hair": ["hair"],
              "shoulders": ["shoulders"]}
    tx, ty = np.meshgrid(np.linspace(-90, 90, 91), np.linspace(-130, 120, 126))
    targets = np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, 60.0)], -1)
    views = ((0, 0), (-35, 0), (35, 0), (0, 20), (0, -20))             # (azimuth, elevation), degrees
    eyes = [700.0 * np.array([np.sin(np.radians(a)) * np.cos(np.radians(e)), np.sin(np.radians(e)),
                              np.cos(np.radians(a)) * np.cos(np.radians(e))]) for a, e in views]
    o = np.repeat(np.asarray(eyes), len(targets), 0)                  # all views' rays in one batch
    d = np.tile(targets, (len(views), 1)) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    view = np.repeat(np.arange(len(views)), len(targets))
    t_all, _ = _hits({**cut, **extras}, o, d)
    t_full, uv = _hits(full, o, d)
    fx, fy = L.uv_to_face(uv.astype(np.float64))
    seen = {}
    for g, names in groups.items():           # where is this part the first surface a ray meets?
        t_rest, _ = _hits({**cut, **{k: v for k, v in extras.items() if k not in names}}, o, d)
        front = t_all < t_rest - 1e-3
        seen[g] = int(front.sum())
        x, y, hit, where = fx[front], fy[front], np.isfinite(t_full[front]), view[front]
        if g in ("eyes", "mouth"):
            # through the opening (1 mm tolerance: facets of the two sheets differ); a ray that grazes
            # a lip may pass one sheet and clip the other: 2 % (at least one per view) within 6 mm
            for tol in (1.0, 6.0):
                if g == "eyes":
                    ok = (np.abs(np.abs(x) - L.EYE[0]) < L.EYE_HALF_WIDTH + tol) & \
                        (y < np.asarray(L.lid_upper(x)) + tol) & (y > np.asarray(L.lid_lower(x)) - tol)
                else:
                    ok = (np.abs(x) < L.MOUTH_HALF_WIDTH + tol) & (np.abs(y - np.asarray(L.lip_line(x))) < 1 + tol)
                bad = ~(ok & hit)
                for k in range(len(views)):
                    allowed = max(1, 0.02 * (where == k).sum()) if tol == 1.0 else 0
                    assert bad[where == k].sum() <= allowed, (g, views[k], tol, np.c_[x, y][bad & (where == k)][:5])
        elif g == "hair":        # never over the brows, eyes, nose or mouth (hanging hair may hide a far cheek);
            # one ray per view may graze the nose on one sheet and miss it on the other
            ok = (y > 55.0) | (np.abs(x) > 45.0) | ~hit
            assert all((~ok & (where == k)).sum() <= 1 for k in range(len(views))), (g, np.c_[x, y, where][~ok][:5])
        else:                    # clothing: nowhere over the face
            assert not hit.any(), (g, np.c_[x, y, where][hit][:5])
    assert seen["eyes"] > 50 and seen["hair"] > 1000 and seen["shoulders"] > 500
    assert seen["mouth"] > (200 if b is not None else 5)


# ------------------------------------------------------------------------------------------ renders

def _render(ident, cam, extras, b=None, **kw):
    top = _open()
    albedo = np.asarray(_albedo(ident, jnp.asarray(top.uv), jnp.zeros(sf.N_EXPRESSIONS) if b is None else b))
    extra = {}
    if "extra_labels" in inspect.signature(skin.render).parameters:
        extra["extra_labels"] = head.extra_labels(extras)
    return skin.render(_verts(ident, top, b), top.faces, cam, albedo=albedo, uv=top.uv, envmap=ENV, spp=4,
                       irradiance_samples=8, diffusion=False, extras=extras, **extra, **kw)


def _save(path, *renders):
    """Keep the renders for a look (sRGB PNG side by side) when Pillow is there."""
    try:
        from PIL import Image
    except ImportError:
        return
    Image.fromarray((np.concatenate([r.srgb for r in renders], 1) * 255).astype(np.uint8)).save(path)


def _pixel(points, cam):
    px, _, vis = camera.project(jnp.asarray(points, jnp.float32), cam)
    assert np.asarray(vis).all()
    return np.floor(np.asarray(px)).astype(int)


def _lum(img, px):
    return img[px[:, 1], px[:, 0]] @ np.array([0.2126, 0.7152, 0.0722])


def test_front_render_reads_as_a_head(tmp_path, ident0):
    cam = camera.camera(96, 96, eye=(0.0, 0.0, 1300.0), target=(0.0, -40.0, 0.0), fov_deg=22.0)
    on = _render(ident0, cam, head.scene(ident0))
    off = _render(ident0, cam, head.scene(ident0, hair=False, shoulders=False))
    _save(tmp_path / "head.png", on, off)
    r = _rig(ident0)
    eyes = _pixel(np.asarray(r.eye_centres), cam)
    assert (on.mask[eyes[:, 1], eyes[:, 0]] < 0.5).all()                    # the eyes are not skin
    # hair over the top of the skin sheet (fy 82-88 mm, above the hairline); without hair it is skin
    crown = _pixel(_points(ident0, [0.0, 0.0], [82.0, 88.0]), cam)
    assert (on.mask[crown[:, 1], crown[:, 0]] < 0.2).all() and (off.mask[crown[:, 1], crown[:, 0]] > 0.8).all()
    # shoulders below the chin and beside the neck: a surface ~1150-1250 mm away, not the backdrop
    neck_y = float(_points(ident0, [0.0], [L.FY_MIN])[0, 1])
    sh = _pixel(np.array([[-120.0, neck_y - 70.0, 0.0], [120.0, neck_y - 70.0, 0.0]]), cam)
    d_on, d_off = on.depth[sh[:, 1], sh[:, 0]], off.depth[sh[:, 1], sh[:, 0]]
    assert (on.mask[sh[:, 1], sh[:, 0]] == 0).all() and (d_on > 1100).all() and (d_on < 1350).all()
    assert (d_off > 1650).all()                                               # there the backdrop shows
    # the backdrop all round the head: the image corners hit the plane 400 mm behind the origin
    for img in (on, off):
        corners = np.array([[1, 1], [1, 94], [94, 1], [94, 94]])
        pos = img.position[corners[:, 0], corners[:, 1]]
        np.testing.assert_allclose(pos[:, 2], -400.0, atol=1.0)
        assert (img.mask[corners[:, 0], corners[:, 1]] == 0).all()
    if getattr(on, "labels", None) is not None and "extra_labels" in inspect.signature(skin.render).parameters:
        lab = on.labels
        ids = {n: i for i, n in enumerate(head.LABEL_NAMES)}
        assert (lab[eyes[:, 1], eyes[:, 0]] == ids["eyes"]).all()
        assert (lab[crown[:, 1], crown[:, 0]] == ids["hair"]).all()
        assert (lab[sh[:, 1], sh[:, 0]] == ids["clothing"]).all()
        assert (lab[corners[:, 0], corners[:, 1]] == ids["background"]).all()


def test_eyes_show_sclera_iris_and_pupil_and_leave_an_opening_when_off(tmp_path, ident0):
    cam = camera.camera(128, 48, eye=(0.0, 30.0, 600.0), target=(0.0, 29.0, 60.0), fov_deg=10.6)   # 0.8 mm/px
    # hair on: it closes the back of the head, so an empty eye opening looks into a dark head
    on = _render(ident0, cam, head.scene(ident0, mouth=False, shoulders=False, background=False))
    off = _render(ident0, cam, head.scene(ident0, eyes=False, mouth=False, shoulders=False, background=False))
    _save(tmp_path / "eyes.png", on, off)
    c = np.asarray(_rig(ident0).eye_centres, np.float64)
    # independent gaze reference: the line from the eyeball centre to the skin point at the canonical
    # eye centre (where SynthFaceDB paints its pupil and puts its pupil landmark)
    g = _points(ident0, [L.EYE[0], -L.EYE[0]], [L.EYE[1]] * 2) - c
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    medial = np.cross(g, [[0.0, 1.0, 0.0]]) * np.array([[1.0], [-1.0]])      # horizontal, towards the nose
    medial /= np.linalg.norm(medial, axis=1, keepdims=True)
    assert (medial[:, 0] * c[:, 0] < 0).all()
    on_ball = lambda deg: c + 12.0 * (np.cos(np.radians(deg)) * g + np.sin(np.radians(deg)) * medial)
    pupil, iris, sclera = _pixel(on_ball(0.0), cam), _pixel(on_ball(20.0), cam), _pixel(on_ball(40.0), cam)
    # radii from the gaze axis: 0 (pupil < 2.2 mm), 4.1 mm (iris < 6 mm), 7.7 mm (sclera)
    for px in (pupil, iris, sclera):
        assert (on.mask[px[:, 1], px[:, 0]] < 0.5).all()                        # eyes, not skin
    lp, li, ls = (_lum(on.linear, px) for px in (pupil, iris, sclera))
    assert (ls > 0.15).all() and (ls > 1.5 * li).all() and (li > 1.5 * lp).all(), (lp, li, ls)
    # eyes off: the same pixels look into the empty opening: dark
    assert (off.mask[pupil[:, 1], pupil[:, 0]] < 0.5).all()
    assert _lum(off.linear, np.concatenate([pupil, iris, sclera])).max() < 0.25 * ls.min()


# --------------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("call, message", [
    (lambda ident: head.scene({"head_width": 1.0}), "identity"),
    (lambda ident: head.scene({k: jnp.stack([v, v]) for k, v in ident.items()}), "single identity"),
    (lambda ident: head.scene(ident, jnp.zeros(5)), "blendweight"),
    (lambda ident: head.mouth(ident, jnp.full(sf.N_EXPRESSIONS, jnp.nan)), "blendweight"),
    (lambda ident: head.hair(ident, length_mm=-5.0), "length_mm"),
    (lambda ident: head.hair(ident, colour=(1.5, 0.0, 0.0)), "colour"),
    (lambda ident: head.hair(ident, n_around=3), "n_around"),
    (lambda ident: head.eyes(ident, gaze=(0.0, 0.0, 0.0)), "gaze"),
    (lambda ident: head.eyes(ident, pupil_mm=7.0), "pupil_mm"),
    (lambda ident: head.eyes(ident, iris=(0.1, 0.2)), "iris"),
    (lambda ident: head.shoulders(ident, width_mm=0.0), "width_mm"),
    (lambda ident: head.background(colour=-0.1), "colour"),
    (lambda ident: head.background(facing=(0.0, 0.0, 0.0)), "facing"),
    (lambda ident: head.background(distance_mm=float("nan")), "distance_mm"),
    (lambda ident: head.scene(ident, seed=-1), "seed"),
    (lambda ident: head.style(ident, seed=1.5), "seed"),
    (lambda ident: head.extra_labels({"hat": {"type": "sphere"}}), "no label"),
    (lambda ident: head.open_topology(sf.topology.Topology(GRID.uv, GRID.faces + len(GRID.uv))), "faces"),
    (lambda ident: head.open_topology(sf.topology.Topology(GRID.uv[:, :1], GRID.faces)), "uv"),
    (lambda ident: head.open_topology(GRID, mouth_half_height_mm=0.0), "mouth_half_height_mm"),
])
def test_bad_input_raises(ident0, call, message):
    with pytest.raises(ValueError, match=message):
        call(ident0)


def _curves(d):
    """Control points (S, K, 4) of a curve shape dict's file (x, y, z, radius)."""
    text = open(d["filename"]).read()
    return np.array([[[float(x) for x in line.split()] for line in block.splitlines()]
                     for block in text.strip().split("\n\n")])


def test_strand_hair_is_seeded_sized_and_combed_down(ident0):
    d = head.hair_strands(ident0, n_strands=300, points=9, radius_mm=0.2)["hair"]
    assert d["type"] == "linearcurve" and d["bsdf"]["type"] == "hair"
    c = _curves(d)
    assert c.shape == (300, 9, 4)
    np.testing.assert_allclose(c[:, 0, 3], 0.2, atol=1e-4)
    np.testing.assert_allclose(c[:, -1, 3], 0.1, atol=1e-4)                 # tapering to the tip
    assert head.hair_strands(ident0, n_strands=300, points=9, radius_mm=0.2)["hair"]["filename"] == d["filename"]
    assert (head.hair_strands(ident0, n_strands=300, points=9, radius_mm=0.2, seed=1)["hair"]["filename"]
            != d["filename"])
    assert (c[:, -1, 1] <= c[:, 0, 1] + 1e-6).mean() > 0.95                 # combed down (or hanging)
    short, long = (_curves(head.hair_strands(ident0, n_strands=300, length_mm=n)["hair"]) for n in (25.0, 180.0))
    assert long[..., 1].min() < short[..., 1].min() - 45.0
    # darker hair absorbs more, in every channel
    s_dark, s_fair = (np.array(scene_files.hair_bsdf(c)["sigma_a"]["value"])
                      for c in ([0.05, 0.04, 0.03], [0.7, 0.55, 0.35]))
    assert (s_dark > s_fair).all() and (s_fair > 0).all()


def test_strand_labels_and_mask_follow_the_curves_themselves(ident0):
    """The mask and label passes use a tube stand-in for curves (curves cannot emit): its hair pixels
    must be where the curves really are (a depth AOV of the curves alone), and strands hide skin."""
    mi = _mitsuba.mi()
    top = head.open_topology(sf.topology.grid_for("5k"))
    v, alb = _verts(ident0, top), np.asarray(_albedo(ident0, jnp.asarray(top.uv)))
    cam = camera.camera(96, 96, eye=(0.0, 0.0, 700.0), target=(0.0, 10.0, 0.0), fov_deg=28)
    ex = head.scene(ident0, hair="strands", eyes=False, mouth=False, shoulders=False, background=False)
    r = skin.render(v, top.faces, cam, albedo=alb, uv=top.uv, spp=4, irradiance_samples=8, envmap=ENV,
                    extras=ex, extra_labels=head.extra_labels(ex), diffusion=False)
    bare = skin.render(v, top.faces, cam, albedo=alb, uv=top.uv, spp=4, irradiance_samples=8, envmap=ENV,
                       diffusion=False)
    # coverage of the curves and of their stand-in: each in front of a white environment, black
    black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    cover = lambda shape: 1.0 - np.asarray(mi.render(mi.load_dict({
        "type": "scene", "hair": {**shape, "bsdf": black}, "env": ENV, "sensor": camera.to_mitsuba(cam, 256),
        "integrator": {"type": "path", "max_depth": 1}})), np.float64)[..., 0]
    curves, tubes = cover(ex["hair"]), cover(skin._emitting_form(ex["hair"]))
    assert curves.sum() > 300
    assert tubes.sum() == pytest.approx(curves.sum(), rel=0.1)               # the same width ...
    assert np.abs(tubes - curves).mean() < 0.1 * curves.mean()              # ... in the same places
    label = r.labels == skin.LABEL_NAMES.index("hair")
    assert label.sum() > 100 and (curves[label] > 0).mean() > 0.97          # labelled hair is real hair
    assert r.mask.sum() < bare.mask.sum() - 50                             # the fringe covers forehead skin
    assert r.mask[label].mean() < 0.2


@pytest.mark.parametrize("call, message", [
    (lambda ident: head.hair_strands(ident, n_strands=0), "n_strands"),
    (lambda ident: head.hair_strands(ident, points=1), "points"),
    (lambda ident: head.hair_strands(ident, radius_mm=-1.0), "radius_mm"),
    (lambda ident: head.scene(ident, hair="wig"), "hair must be"),
])
def test_bad_strand_input_raises(ident0, call, message):
    with pytest.raises(ValueError, match=message):
        call(ident0)
