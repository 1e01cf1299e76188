"""Scene files: the shipped scenes are valid and every kind of mistake is refused in one line."""

from __future__ import annotations

import copy
import json
import math
import time

import numpy as np
import pytest

from services.sim.render import render_band
from services.sim.scene import (
    MAX_CORNERS, MAX_DEPTH, MAX_ITEMS, MAX_OBJECTS, MAX_SCENE_BYTES, QUOTE_CHARS, SceneError, load_scene, parse_scene,
    shipped_scenes, vocab_name,
)  # fmt: skip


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


# -- limits: no file makes loading slow, deep or huge ---------------------------------------------------------


def refused_quickly(text: str, file: str, problem: str, *, json_format: bool = False) -> str:
    """The one line a document is refused with, within a second, short whatever the document holds."""
    t0 = time.monotonic()
    with pytest.raises(SceneError) as info:
        parse_scene(text, file, json_format=json_format)
    message = str(info.value)
    assert time.monotonic() - t0 < 1.0, message
    assert "\n" not in message and len(message) < 300, message
    assert message.startswith(f"{file}: ") and problem in message, message
    return message


SMALL_ROOM = "room: [[-2, -1.5], [2, -1.5], [2, 1.5], [-2, 1.5]]\nrobot: {x: 0, y: 0}\n"


def test_a_key_that_is_not_a_plain_value_is_refused():
    """``? [1, 2]`` made PyYAML's mapping a TypeError traceback: unhashable."""
    refused_quickly("? [1, 2]\n: 3\n" + SMALL_ROOM, "key.yaml", "a key must be a plain value, not a list")
    refused_quickly("? {a: 1}\n: 3\n" + SMALL_ROOM, "key.yaml", "not a dict")


def test_yaml_anchors_and_aliases_are_refused():
    """A billion laughs: 500 bytes of aliases quoted whole in a message was a MemoryError after 39 s."""
    levels = "abcdefghij"
    parts = ["&a [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    parts += [f"&{c} [" + ", ".join([f"*{p}"] * 9) + "]" for p, c in zip(levels, levels[1:])]
    refused_quickly(SMALL_ROOM + "name: [" + ", ".join(parts) + "]\n", "laughs.yaml", "anchors and aliases")
    refused_quickly(SMALL_ROOM + "tasks: [{instruction: go, target: &t [0, 0]}, {instruction: stay, target: *t}]\n",
                    "alias.yaml", "anchors and aliases")  # fmt: skip


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 30_000])
def test_nesting_is_bounded_before_it_recurses(depth):
    """100 000 levels was a RecursionError traceback in both parsers; the depth is counted before recursing."""
    refused_quickly("room: " + "[" * depth + "]" * depth + "\n", "deep.yaml", f"nested deeper than {MAX_DEPTH} levels")
    refused_quickly('{"room": ' + "[" * depth + "]" * depth + "}", "deep.json", f"nested deeper than {MAX_DEPTH} levels",
                    json_format=True)  # fmt: skip
    block = "room:\n" + "".join("  " * i + "-\n" for i in range(1, min(depth, 200)))  # indentation: 40 kB at most
    refused_quickly(block, "block.yaml", f"nested deeper than {MAX_DEPTH} levels")


def test_the_file_size_is_capped_and_read_bounded(tmp_path):
    """A 9.4 MB scene of 140 000 objects was still parsing after 120 s."""
    big = SMALL_ROOM + "# " + "x" * MAX_SCENE_BYTES + "\n"
    refused_quickly(big, "big.yaml", f"larger than {MAX_SCENE_BYTES // 1024} KiB")
    path = tmp_path / "big.json"
    path.write_text(json.dumps({**base_doc(), "name": "x" * (10 * MAX_SCENE_BYTES)}))
    with pytest.raises(SceneError, match="larger than 64 KiB"):
        load_scene(path)
    with pytest.raises(SceneError, match="larger than 64 KiB"):  # never read whole: it has no end
        load_scene("/dev/zero")


def test_the_counts_of_objects_regions_tasks_and_corners_are_capped():
    doc = base_doc()
    doc["objects"] = [{"label": "chair", "center": [-1.9 + 0.03 * i, -1.4], "size": [0.01, 0.01, 0.5]} for i in range(MAX_OBJECTS + 1)]
    refused_quickly(json.dumps(doc), "crowd.json", f"objects: {MAX_OBJECTS + 1} entries; a scene has at most {MAX_OBJECTS}", json_format=True)
    doc = base_doc()
    doc["tasks"] = doc["tasks"] * (MAX_ITEMS + 1)
    refused_quickly(json.dumps(doc), "tasks.json", f"tasks: {MAX_ITEMS + 1} entries", json_format=True)
    doc = base_doc()
    n = MAX_CORNERS + 1
    doc["room"] = [[2 * math.cos(2 * math.pi * k / n), 1.5 * math.sin(2 * math.pi * k / n)] for k in range(n)]
    refused_quickly(json.dumps(doc), "room.json", f"room: {n} corners; a polygon has at most {MAX_CORNERS}", json_format=True)
    doc = base_doc()
    doc["objects"] = doc["objects"] * 0 + [{"label": "chair", "center": [-1.9 + 0.03 * i, -1.4], "size": [0.01, 0.01, 0.5]}
                                           for i in range(MAX_OBJECTS)]  # fmt: skip
    assert len(load_doc(doc).objects) == MAX_OBJECTS  # the most is allowed


def test_quoted_values_are_cut_short():
    doc = base_doc()
    doc["objects"][0]["label"] = "x" * 5000
    message = refused_quickly(json.dumps(doc), "long.json", "is not an LVIS v1 name", json_format=True)
    assert "x" * (QUOTE_CHARS + 1) not in message
    doc = base_doc()
    doc["name"] = [[1] * 50] * 50
    refused_quickly(json.dumps(doc), "list.json", "name: expected a string, got list", json_format=True)
    doc = base_doc()
    doc["y" * 5000] = 1
    message = refused_quickly(json.dumps(doc), "key.json", "unknown field", json_format=True)
    assert "y" * (QUOTE_CHARS + 1) not in message
    refused_quickly(SMALL_ROOM.replace("x: 0", "x: " + "9" * 400), "huge.yaml", "robot.x: must be finite")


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
