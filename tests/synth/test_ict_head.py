"""Full-head scenes of the ICT-FaceKit head (facejax.synth.ict_head): every part is there and made of
ICT's own vertices, the iris shows through the sclera, the lashes grow from the lids, the hair sits on
the scalp, a tiny render reads as a head and an open jaw shows the tongue a closed mouth hides."""

import functools

import jax
import numpy as np
import pytest
import trimesh

from facejax.data.ict import facekit
from facejax.data.ict.model import ICT
from facejax.geometry import mesh as gmesh
from facejax.render import _mitsuba, camera, lighting
from facejax.synth import ict_head

EYE_PARTS = {f"{p}_{s}" for p in ("sclera", "iris", "lacrimal", "caruncle", "eyelashes") for s in ("left", "right")}
MOUTH_PARTS = {"teeth_upper", "teeth_lower", "gums_tongue"}
ENV = {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}


@functools.cache
def _ident():
    return ICT.sample_identity(jax.random.PRNGKey(0))


@functools.cache
def _head(expression: str = "neutral") -> np.ndarray:
    b = None if expression == "neutral" else ICT.blendweights(expression)
    v = np.asarray(ICT.head(_ident(), b), np.float64)
    v.flags.writeable = False
    return v


def _b(expression):
    return None if expression == "neutral" else ICT.blendweights(expression)


@functools.cache
def _scene(expression: str = "neutral", hair="shell") -> dict:
    return ict_head.scene(_ident(), _b(expression), head=_head(expression), hair=hair)


def _ply(path: str) -> trimesh.Trimesh:
    """The mesh of a binary PLY the module wrote (float32 vertex properties, x y z first; int32
    triangles), every vertex kept (trimesh's loader drops the unused ones), read independently."""
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode().splitlines()
    n_v = int(next(x for x in lines if x.startswith("element vertex")).split()[-1])
    n_f = int(next(x for x in lines if x.startswith("element face")).split()[-1])
    n_p = sum(x.startswith("property float") for x in lines)
    v = np.frombuffer(data[end:end + 4 * n_p * n_v], "<f4").reshape(n_v, n_p)[:, :3].astype(np.float64)
    f = np.frombuffer(data[end + 4 * n_p * n_v:], np.dtype([("n", "u1"), ("i", "<i4", (3,))]), count=n_f)
    assert (f["n"] == 3).all()
    return trimesh.Trimesh(v, f["i"].astype(np.int64), process=False)


def _eye_centre(side: str) -> np.ndarray:
    s = _head()[slice(*facekit.PARTS[f"sclera_{side}"])]
    sol = np.linalg.lstsq(np.c_[2 * s, np.ones(len(s))], (s * s).sum(1), rcond=None)[0]
    return sol[:3]


# ---------------------------------------------------------------------------------------- the parts

def test_scene_has_every_part_with_a_label_and_loads():
    extras = _scene()
    assert set(extras) == EYE_PARTS | MOUTH_PARTS | {"hair", "shoulders", "background"}
    labels = ict_head.extra_labels(extras)
    assert {labels[k] for k in EYE_PARTS} == {"eyes"} and {labels[k] for k in MOUTH_PARTS} == {"inner_mouth"}
    assert (labels["hair"], labels["shoulders"], labels["background"]) == ("hair", "clothing", "background")
    # the switches add exactly their own shapes
    only = ict_head.scene(_ident(), head=_head(), eyes=False, lashes=False, mouth=True, hair=False, shoulders=False,
                          background=False)
    assert set(only) == MOUTH_PARTS
    mi = _mitsuba.mi()
    for name, d in extras.items():
        box = mi.load_dict(d).bbox()
        if name != "background":              # everything near the head, in mm
            lo, hi = np.asarray(box.min), np.asarray(box.max)
            assert np.all(lo > [-300, -700, -200]) and np.all(hi < [300, 200, 200]), name


def test_mesh_parts_are_icts_own_vertices():
    v = _head()
    extras = _scene()
    for name, part in ict_head.PART_SHAPES.items():
        m = _ply(extras[name]["filename"])
        lo, hi = facekit.PARTS[part]
        assert len(m.vertices) == hi - lo, name
        np.testing.assert_allclose(m.vertices, v[lo:hi], atol=1e-3, err_msg=name)
    s = ict_head.skin(_ident(), head=v)
    n = facekit.PARTS["skin"][1]
    assert s.verts.shape == (n, 3) and s.albedo.shape == (n, 3) and s.uv.shape == (n, 2)
    assert len(s.faces) == len(ICT.data.skin_faces) and s.faces.max() == n - 1
    lab = ict_head.LABELS
    names = ("background", "skin", "brows", "eyes", "inner_mouth", "hair", "clothing")
    assert (s.labels[slice(*facekit.PARTS["eye_socket_left"])] == names.index("eyes")).all()
    assert (s.labels[slice(*facekit.PARTS["mouth_socket"])] == names.index("inner_mouth")).all()
    assert (s.labels[:facekit.PARTS["face"][1]] == names.index("brows")).sum() > 50
    assert lab["teeth_upper"] == names.index("inner_mouth")


def test_the_iris_shows_through_the_sclera_not_under_a_white_shell():
    # rays straight down each eye's axis, from in front, meet the iris shell first: the cornea of the
    # sclera shell is cut out (ICT's sclera shell covers the whole eyeball, iris included)
    extras = _scene()
    skin = ict_head.skin(_ident(), head=_head())
    names = ["skin"] + sorted(k for k in extras if k in ict_head.PART_SHAPES or k.startswith("eyelashes"))
    meshes = [trimesh.Trimesh(skin.verts, skin.faces, process=False)] + [_ply(extras[k]["filename"]) for k in names[1:]]
    owner = np.concatenate([np.full(len(m.faces), i) for i, m in enumerate(meshes)])
    world = trimesh.util.concatenate(meshes)

    def first_hit(origin, direction):
        locs, _, tri = world.ray.intersects_location([origin], [direction], multiple_hits=True)
        return names[owner[tri[np.argmin(np.linalg.norm(locs - origin, axis=1))]]] if len(tri) else None

    for side in ("left", "right"):
        s = _head()[slice(*facekit.PARTS[f"sclera_{side}"])]
        c = _eye_centre(side)
        apex = s[s[:, 2] > s[:, 2].max() - 0.5].mean(0)
        axis = (apex - c) / np.linalg.norm(apex - c)
        for off in ([0, 0, 0], [1.5, 0, 0], [0, 1.5, 0], [-2.0, -1.0, 0]):
            assert first_hit(c + 80 * axis + np.asarray(off), -axis) == f"iris_{side}", (side, off)
        # 9 mm off the axis (beyond the iris's 5.5 mm), the white of the eye
        across = np.cross(axis, [0.0, 1.0, 0.0])
        assert first_hit(c + 80 * axis + 9.0 * across, -axis) in (f"sclera_{side}", f"lacrimal_{side}")
    # the sclera shell keeps its vertices but drops the faces over the iris disc
    n_mat = int((ICT.data.kit.material == ICT.data.kit.materials.index("M_ScleraLeft")).sum())
    assert 0.5 * n_mat < len(_ply(extras["sclera_left"]["filename"]).faces) < 0.9 * n_mat


def test_lashes_grow_from_the_lids_outward_and_follow_a_blink():
    for side in ("left", "right"):
        lash = _ply(_scene()["eyelashes_" + side]["filename"])
        card = _head()[slice(*facekit.PARTS[f"eyelashes_{side}"])]
        # ribbons: 6 points x 2 vertices per lash; roots are the first two vertices of each lash
        per = lash.vertices.reshape(-1, 12, 3)
        roots, tips = per[:, :2].mean(1), per[:, -2:].mean(1)
        c = _eye_centre(side)
        # the roots lie on ICT's cards (within 0.5 mm of a card vertex's neighbourhood) and near the lid
        d_root = np.min(np.linalg.norm(roots[:, None] - card[None], axis=-1), 1)
        assert np.percentile(d_root, 90) < 1.5
        assert (np.linalg.norm(tips - c, axis=1) > np.linalg.norm(roots - c, axis=1) + 1.0).mean() > 0.9
        assert 150 < len(per) < 400
    # a left blink moves the left lashes down, not the right ones
    blink = ict_head.eyelashes(_ident(), ICT.blendweights("eyeBlink_L"), head=_head("eyeBlink_L"))
    open_ = _scene()
    dy = {s: _ply(blink[f"eyelashes_{s}"]["filename"]).vertices[:, 1].mean()
          - _ply(open_[f"eyelashes_{s}"]["filename"]).vertices[:, 1].mean() for s in ("left", "right")}
    assert dy["left"] < -1.0 and abs(dy["right"]) < 0.3


@functools.cache
def _skin_index():
    s = ict_head.skin(_ident(), head=_head())
    return s, gmesh.surface_index(gmesh.Mesh(s.verts, s.faces))


def test_hair_shell_sits_on_the_scalp_closed_and_outside_the_skin():
    m = _ply(_scene()["hair"]["filename"])
    # one vertex per position (the UV seam at the back duplicates vertices): closed, facing outward
    _, first, inv = np.unique(np.round(m.vertices, 4), axis=0, return_index=True, return_inverse=True)
    closed = trimesh.Trimesh(m.vertices[first], inv.reshape(-1)[m.faces], process=False)
    assert closed.is_watertight and closed.is_winding_consistent and closed.volume > 0
    s, index = _skin_index()
    loc = gmesh.locate(np.asarray(m.vertices), index)
    scalp = np.asarray(ICT.fields.scalp, np.float64)[:len(s.verts)]
    at = np.einsum("kc,kc->k", loc.bary, scalp[s.faces[loc.face_ids]])
    assert at.min() > 0.45                                  # nowhere off the scalp (the hairline is 0.5)
    assert loc.distance.min() > 0.15 and loc.distance.max() < 15.0
    # it covers the crown and the back of the head, and stops above the brows
    v = np.asarray(m.vertices)
    assert v[:, 1].max() > s.verts[:, 1].max() + 3.0
    assert v[:, 2].min() < s.verts[:facekit.PARTS["head_neck"][1], 2].min() + 10.0
    brows = s.verts[:facekit.PARTS["face"][1]][ICT.fields.brow[:facekit.PARTS["face"][1]] > 0.5]
    front = v[v[:, 2] > brows[:, 2].min()]
    assert front[:, 1].min() > brows[:, 1].max() + 10.0


def test_strands_root_on_the_scalp_and_hang():
    d = ict_head.hair_strands(_ident(), head=_head(), n_strands=2000, length_mm=150.0)["hair"]
    assert d["type"] == "linearcurve" and d["bsdf"]["type"] == "hair"
    blocks = [b for b in open(d["filename"]).read().split("\n\n") if b.strip()]
    strands = [np.array([[float(x) for x in line.split()] for line in b.splitlines()]) for b in blocks]
    assert len(strands) > 1500 and all(len(p) >= 2 for p in strands)
    roots = np.array([p[0, :3] for p in strands])
    tips = np.array([p[-1, :3] for p in strands])
    s, index = _skin_index()
    loc = gmesh.locate(roots, index)
    scalp = np.asarray(ICT.fields.scalp, np.float64)[:len(s.verts)]
    assert np.einsum("kc,kc->k", loc.bary, scalp[s.faces[loc.face_ids]]).min() > 0.45
    assert np.median(tips[:, 1] - roots[:, 1]) < -40.0       # long hair falls
    again = ict_head.hair_strands(_ident(), head=_head(), n_strands=2000, length_mm=150.0)["hair"]
    assert again["filename"] == d["filename"]                # deterministic


# ------------------------------------------------------------------------------------------- renders

@functools.cache
def _render(expression: str, mouth_close_up: bool):
    if mouth_close_up:     # looking at the middle of the open mouth (iBUG 62 and 66, the inner lips)
        lm = ICT.data.kit.landmarks
        c = 0.5 * (_head("jawOpen")[lm[62]] + _head("jawOpen")[lm[66]])
        cam = camera.camera(64, 64, eye=c + [0.0, 0.0, 300.0], target=c, fov_deg=10.0)
    else:
        cam = ict_head.portrait_camera(64, yaw_deg=10.0)
    # relabel the teeth and the gums and tongue so their pixels can be told apart from the dark socket
    v = _head(expression)
    s = ict_head.skin(_ident(), _b(expression), head=v)
    extras = _scene(expression)
    labels = {**ict_head.extra_labels(extras), "gums_tongue": "clothing", "teeth_upper": "brows",
              "teeth_lower": "brows"}
    from facejax.render import skin as _skin
    return _skin.render(s.verts, s.faces, cam, albedo=s.albedo, uv=s.uv, skin_labels=s.labels, envmap=ENV, spp=4,
                        irradiance_samples=8, extras=extras, extra_labels=labels, diffusion=False)


def test_tiny_render_is_finite_and_reads_as_a_head():
    r = ict_head.render(_ident(), None, ict_head.portrait_camera(64, yaw_deg=10.0), hair="shell", spp=4,
                        irradiance_samples=8, envmap=lighting.envmap_emitter(lighting.uniform(1.0)), diffusion=False)
    assert r.srgb.shape == (64, 64, 3) and np.isfinite(r.linear).all()
    names = ("background", "skin", "brows", "eyes", "inner_mouth", "hair", "clothing")
    lab = r.labels
    centre = lab[20:44, 20:44]
    assert (centre == names.index("skin")).mean() > 0.5                  # the face fills the middle
    assert (lab == names.index("eyes")).sum() >= 2                        # both eyes show
    assert (lab[:20] == names.index("hair")).sum() > 20                   # hair on top
    assert (lab[48:] == names.index("clothing")).sum() > 100              # shoulders below
    assert (lab[:, :6] == names.index("background")).mean() > 0.5         # the backdrop at the sides
    face = r.linear[lab == names.index("skin")].mean(0)
    back = r.linear[lab == names.index("background")].mean(0)
    assert np.abs(face - back).max() > 0.02 and face[0] > face[2]         # skin is redder than the grey backdrop


def test_open_jaw_shows_the_tongue_a_closed_mouth_hides():
    names = ("background", "skin", "brows", "eyes", "inner_mouth", "hair", "clothing")
    closed, opened = _render("neutral", True), _render("jawOpen", True)
    win = (slice(16, 48), slice(16, 48))
    tongue = lambda r: (r.labels[win] == names.index("clothing")).sum()   # gums_tongue, relabelled
    inner = lambda r: np.isin(r.labels[win], [names.index(k) for k in ("clothing", "brows", "inner_mouth")]).mean()
    assert tongue(closed) == 0 and tongue(opened) > 30
    assert inner(opened) > inner(closed) + 0.2
    lum = lambda r: (r.linear[win] @ [0.2126, 0.7152, 0.0722]).mean()
    assert lum(opened) < 0.8 * lum(closed)                                 # the mouth's inside is darker
    assert np.isfinite(opened.linear).all()


# --------------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("call, message", [
    (lambda: ict_head.scene({"shape": np.zeros(100)}), "ICT identity"),
    (lambda: ict_head.scene(_ident(), np.zeros(24)), "53"),
    (lambda: ict_head.scene(_ident(), hair="wig"), "hair must be"),
    (lambda: ict_head.eyelashes(_ident(), per_card=0), "per_card"),
    (lambda: ict_head.skin(_ident(), head=np.zeros((10, 3))), "head must be"),
    (lambda: ict_head.portrait_camera(64, yaw_deg=float("nan")), "yaw_deg"),
    (lambda: ict_head.extra_labels({"wig": {}}), "no label"),
])
def test_bad_input_raises(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_style_is_deterministic_and_seeded():
    a, b, c = ict_head.style(_ident()), ict_head.style(_ident()), ict_head.style(_ident(), seed=1)
    assert a == b and a != c
    assert all(0.0 <= x <= 1.0 for x in a.hair_colour + a.cloth_colour + a.backdrop_colour)
