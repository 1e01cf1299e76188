"""Scene files: the shipped scenes are valid and every kind of mistake is refused in one line."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest

from services.sim.render import render_band
from services.sim.scene import SceneError, load_scene, parse_scene, shipped_scenes, vocab_name


def base_doc() -> dict:
    """A small valid scene: a 4 x 3 m room, a chair, a microwave oven on a counter, a kitchen."""
    return {
        "name": "t",
        "room": [[-2, -1.5], [2, -1.5], [2, 1.5], [-2, 1.5]],
        "objects": [
            {"label": "chair", "center": [1.0, 0.5], "size": [0.4, 0.4, 0.9], "color": [10, 20, 30]},
            {"label": "microwave_oven", "center": [-1.5, 1.2], "size": [0.5, 0.4, 0.3], "elevation": 0.9},
        ],
        "regions": [{"name": "kitchen", "polygon": [[-2, 0.5], [-0.5, 0.5], [-0.5, 1.5], [-2, 1.5]]}],
        "robot": {"x": 0.0, "y": 0.0, "yaw": 0.0},
        "tasks": [{"instruction": "Go to the kitchen", "target": [-1.2, 0.3]}],
    }


def load_doc(doc: dict, file: str = "bad.json"):
    return parse_scene(json.dumps(doc), file, json_format=True)


def test_a_valid_document_loads_with_defaults_and_vocabulary_names():
    scene = load_doc(base_doc())
    assert scene.name == "t" and scene.wall_height_m == 2.4
    assert scene.robot.radius == 0.3 and scene.robot.camera_height_m == 1.2
    chair, oven = scene.objects
    assert (chair.label, chair.vocab_name) == ("chair", "chair")
    assert (oven.label, oven.vocab_name) == ("microwave_oven", "microwave oven")
    assert oven.has_support and not chair.has_support and chair.yaw == 0.0
    assert [s.kind for s in scene.solids] == ["object", "object", "support"]
    assert scene.tasks[0].success_radius == 0.5
    assert scene.region_at(-1.0, 1.0) == "kitchen" and scene.region_at(1.0, -1.0) == ""


@pytest.mark.parametrize(
    "label, expected",
    [
        ("microwave_oven", "microwave oven"),
        ("television_set", "television set"),
        ("monitor_(computer_equipment)", "monitor (computer equipment) computer monitor"),
        ("bookcase", "bookcase"),
        ("kitchen_table", "kitchen table"),
        ("bow_(weapon)", "bow (weapon)"),
        ("microwave", None),
        ("monitor", None),
    ],
)
def test_labels_map_to_the_detector_vocabulary(label, expected):
    assert vocab_name(label) == expected


def mutate(path, value):
    """A document with one field set (``value`` is DELETE to remove it)."""

    def apply(doc):
        node = doc
        for key in path[:-1]:
            node = node[key]
        if value is DELETE:
            del node[path[-1]]
        else:
            node[path[-1]] = value
        return doc

    return apply


DELETE = object()

MISTAKES = [
    # (change, field, problem)
    (mutate(["colour"], [1, 2, 3]), "colour", "unknown field"),
    (mutate(["objects", 0, "colour"], [1, 2, 3]), "objects[0].colour", "unknown field"),
    (mutate(["robot", "heading"], 1.0), "robot.heading", "unknown field"),
    (mutate(["objects", 1, "label"], DELETE), "objects[1].label", "missing"),
    (mutate(["robot"], DELETE), "robot", "missing"),
    (mutate(["tasks", 0, "target"], DELETE), "tasks[0].target", "missing"),
    (mutate(["objects", 0, "size"], "big"), "objects[0].size", "expected a list of 3 numbers"),
    (mutate(["objects", 0, "size"], [0.4, 0.4]), "objects[0].size", "expected 3 numbers, got 2"),
    (mutate(["objects", 0, "center"], [1.0, "a"]), "objects[0].center[1]", "expected a number"),
    (mutate(["robot", "x"], True), "robot.x", "expected a number, got boolean"),
    (mutate(["objects", 0, "label"], 7), "objects[0].label", "expected a string"),
    (mutate(["objects", 0, "support"], "yes"), "objects[0].support", "expected true or false"),
    (mutate(["objects", 0, "size"], [0.4, -0.4, 0.9]), "objects[0].size[1]", "must be positive"),
    (mutate(["objects", 0, "size"], [0.4, 0.4, 0.0]), "objects[0].size[2]", "must be positive"),
    (mutate(["objects", 1, "elevation"], -0.1), "objects[1].elevation", "must be at least 0"),
    (mutate(["robot", "radius"], -0.3), "robot.radius", "must be positive"),
    (mutate(["tasks", 0, "success_radius"], 0), "tasks[0].success_radius", "must be positive"),
    (mutate(["objects", 0, "center"], [float("nan"), 0.5]), "objects[0].center[0]", "must be finite"),
    (mutate(["robot", "yaw"], float("inf")), "robot.yaw", "must be finite"),
    (mutate(["objects", 0, "color"], [10, 20, 300]), "objects[0].color[2]", "integer in [0, 255]"),
    (mutate(["room"], [[-2, -1.5], [-2, 1.5], [2, 1.5], [2, -1.5]]), "room", "clockwise"),
    (mutate(["room"], [[-2, -1.5], [2, 1.5], [2, -1.5], [-2, 1.5]]), "room", "not a simple polygon"),
    (mutate(["room"], [[-2, -1.5], [2, -1.5]]), "room", "at least 3 corners"),
    (mutate(["room"], [[-2, -1.5], [2, -1.5], [2, -1.5], [-2, 1.5]]), "room", "coincide"),
    (mutate(["regions", 0, "polygon"], [[0, 0], [1, 1], [1, 0], [0, 1]]), "regions[0].polygon", "not a simple polygon"),
    (mutate(["objects", 0, "center"], [1.9, 0.5]), "objects[0]", "footprint leaves the room"),
    (mutate(["objects", 0, "yaw"], 0.7854), "objects[0]", None),  # rotated but inside: must load (see below)
    (mutate(["objects", 0, "size"], [0.4, 0.4, 2.5]), "objects[0].size", "above the ceiling"),
    (mutate(["objects", 1, "center"], [1.1, 0.6]), "objects[1]", "overlaps objects[0] (chair)"),
    (mutate(["robot"], {"x": 0.65, "y": 0.5}), "robot", "overlaps objects[0] (chair)"),
    (mutate(["robot", "y"], -1.3), "robot", "overlaps the wall room[0]-room[1]"),
    (mutate(["robot", "x"], 5.0), "robot", "outside the room"),
    (mutate(["tasks", 0, "target"], [3.0, 0.0]), "tasks[0].target", "outside the room"),
    (mutate(["tasks", 0, "target"], [1.0, 0.5]), "tasks[0].target", "inside objects[0] (chair)"),
    (mutate(["objects", 0, "label"], "microwave"), "objects[0].label", "'microwave' is not an LVIS v1 name"),
    (mutate(["objects", 0, "label"], "sofa_chair"), "objects[0].label", "not an LVIS v1 name"),
    (mutate(["regions", 0, "name"], ""), "regions[0].name", "must not be empty"),
    (mutate(["robot", "camera_height_m"], 2.5), "robot.camera_height_m", "not below the ceiling"),
    (mutate(["objects"], {"label": "chair"}), "objects", "expected a list"),
]


@pytest.mark.parametrize("change, field, problem", MISTAKES, ids=[f"{m[1]}:{m[2]}" for m in MISTAKES])
def test_each_mistake_is_refused_with_one_line_naming_file_field_and_problem(change, field, problem):
    doc = change(copy.deepcopy(base_doc()))
    if problem is None:
        load_doc(doc)  # the control case: a legal change loads
        return
    with pytest.raises(SceneError) as info:
        load_doc(doc, "scenes/bad.json")
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"scenes/bad.json: {field}: "), message
    assert problem in message, message


def test_a_region_name_may_not_repeat():
    doc = base_doc()
    doc["regions"].append(copy.deepcopy(doc["regions"][0]))
    with pytest.raises(SceneError, match=r"^bad.json: regions\[1\].name: 'kitchen' repeats regions\[0\]$"):
        load_doc(doc)


def test_a_document_that_is_not_a_mapping_is_refused():
    with pytest.raises(SceneError, match=r"^x.json: scene: expected a mapping, got list$"):
        parse_scene("[1, 2]", "x.json", json_format=True)


def test_yaml_mistakes_name_the_file(tmp_path):
    bad_syntax = tmp_path / "syntax.yaml"
    bad_syntax.write_text("room: [[0, 0], [1, 0]\nrobot: {x: 0}\n")
    with pytest.raises(SceneError, match=r"syntax.yaml: scene: not valid YAML at line \d+"):
        load_scene(bad_syntax)
    repeated = tmp_path / "repeated.yaml"
    repeated.write_text("room: [[0, 0], [3, 0], [3, 3], [0, 3]]\nrobot: {x: 1.5, y: 1.5, x: 1.0}\n")
    with pytest.raises(SceneError, match=r"repeated.yaml: scene: not valid YAML .*repeated key 'x'"):
        load_scene(repeated)


def test_yaml_and_json_files_load_alike(tmp_path):
    import yaml

    doc = base_doc()
    doc["objects"][0]["yaw"] = 1e-1  # YAML 1.1 would read "1e-1" as a string; the loader reads a number
    (tmp_path / "s.json").write_text(json.dumps(doc))
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(doc).replace("0.1", "1e-1"))
    a, b = load_scene(tmp_path / "s.json"), load_scene(tmp_path / "s.yaml")
    assert a.objects[0].yaw == b.objects[0].yaw == 0.1
    assert np.array_equal(a.room, b.room) and a.tasks == b.tasks and a.source.endswith("s.json")


def test_unknown_scene_name_lists_the_shipped_ones():
    with pytest.raises(SceneError, match=r"^nowhere: scene: no such file .*basic"):
        load_scene("nowhere")
    assert {"basic", "advanced"} <= set(shipped_scenes())


@pytest.mark.parametrize("name", ["basic", "advanced"])
def test_shipped_scene_starts_and_targets_are_valid(name):
    scene = load_scene(name)
    assert scene.name == name
    r = scene.robot.radius
    gap, what = scene.clearance(scene.robot.x, scene.robot.y)
    assert gap >= r, f"start touches {what.describe()}"
    previous = (scene.robot.x, scene.robot.y)
    for i, task in enumerate(scene.tasks):
        x, y = task.target
        assert scene.inside_room(x, y), f"tasks[{i}] target outside the room"
        gap, what = scene.clearance(x, y)
        assert gap >= r + 0.05, f"tasks[{i}] target: the robot would touch {what.describe()} ({gap:.2f} m)"
        # a stop 0.7 m before an obstacle straight ahead is still within success_radius of the target
        assert gap <= 0.7 + task.success_radius, f"tasks[{i}] target {gap:.2f} m from anything: nothing to stop at"
        assert math.dist(previous, task.target) > task.success_radius, f"tasks[{i}] is done before it starts"
        if name == "advanced":
            previous = task.target  # the advanced tasks run in sequence


def test_basic_kitchen_target_lies_in_the_kitchen():
    scene = load_scene("basic")
    kitchen = [t for t in scene.tasks if "kitchen" in t.instruction]
    assert kitchen and scene.region_at(*kitchen[0].target) == "kitchen"
    assert {o.label for o in scene.objects} >= {"microwave_oven", "desk", "chair", "bookcase", "kitchen_table"}


def test_advanced_runs_the_papers_sequence_and_hides_the_microwave_from_the_start():
    scene = load_scene("advanced")
    assert [t.instruction for t in scene.tasks] == [
        "Look at the large TV display on the wooden table",
        "Look at the multiple small PC monitors on the white desk near the bookshelf",
        "Check the microwave oven",
    ]
    labels = [o.label for o in scene.objects]
    assert labels.count("monitor_(computer_equipment)") >= 2 and "television_set" in labels
    _, truth = render_band(scene, (scene.robot.x, scene.robot.y, scene.robot.yaw))
    seen = set(truth.labels())
    assert "microwave oven" not in seen
    assert {"television set", "monitor (computer equipment) computer monitor"} <= seen
    # from the microwave task's target it is in plain view
    _, truth = render_band(scene, (*scene.tasks[2].target, 0.0))
    assert "microwave oven" in truth.labels()
