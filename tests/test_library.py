"""Tests of the SkillLibrary: structure, occurrence statistics, errors that change nothing, export."""

from __future__ import annotations

import json
import math

import pytest
import torch

from torchrl_sileo.plotting import plot_skill_graph
from torchrl_sileo.skills.library import SkillLibrary


def _lib(n_prim: int = 3, **kwargs) -> tuple[SkillLibrary, list[int]]:
    lib = SkillLibrary(2, **kwargs)
    ids = [lib.add_primitive(torch.tensor([float(i), -float(i)]), step=0) for i in range(n_prim)]
    return lib, ids


def _snapshot(lib: SkillLibrary) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in lib.state_dict().items()}


def _assert_unchanged(lib: SkillLibrary, before: dict[str, torch.Tensor]) -> None:
    for k, v in lib.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_composites_flatten_and_link():
    lib, (a, b, c) = _lib(max_length=6)
    ab = lib.add_composite(a, b, step=5)
    abc = lib.add_composite(ab, c, step=7)
    cab = lib.add_composite(c, ab, step=8)
    assert lib.sequence[abc, :3].tolist() == [a, b, c] and int(lib.length[abc]) == 3
    assert lib.sequence[cab, :3].tolist() == [c, a, b]
    assert (int(lib.parent[abc]), int(lib.continuation[abc])) == (ab, c)
    assert (int(lib.parent[a]), int(lib.continuation[a])) == (-1, -1)
    assert int(lib.created_step[abc]) == 7
    assert lib.is_primitive.tolist()[:6] == [True, True, True, False, False, False]
    actions, lengths = lib.expand(torch.tensor([[abc, a]]))
    assert actions.shape == (1, 2, 6, 2) and lengths.tolist() == [[3, 1]]
    expected = torch.stack([lib.primitive_action[i] for i in (a, b, c)])
    assert torch.equal(actions[0, 0, :3], expected)
    assert torch.equal(actions[0, 0, 3:], torch.zeros(3, 2))
    assert lib.find([a, b, c]) == abc and lib.find([b, a]) is None


def test_record_decays_counts():
    lib, (a, b, c) = _lib(decay=0.5)
    lib.record(torch.tensor([a, a, b, -1]))
    lib.record(torch.tensor([[c, a]]))
    # a: 2 * 0.5 + 1, b: 1 * 0.5, c: 1
    assert lib.occurrences[:3].tolist() == [2.0, 0.5, 1.0]
    lib.record(torch.tensor([b]), decay=1.0)
    assert lib.occurrences[:3].tolist() == [2.0, 1.5, 1.0]


def test_occurrence_entropy():
    lib, ids = _lib(4)
    assert float(lib.occurrence_entropy()) == 0.0
    lib.record(torch.tensor(ids))
    assert math.isclose(float(lib.occurrence_entropy()), math.log(4), rel_tol=1e-9)
    lib.set_occurrences([ids[0]], torch.tensor(3.0))
    p = torch.tensor([3.0, 1, 1, 1]) / 6
    assert math.isclose(float(lib.occurrence_entropy()), float(-(p * p.log()).sum()), rel_tol=1e-6)


def test_retire_and_slot_reuse():
    lib, (a, b, c) = _lib(max_skills=4)
    ab = lib.add_composite(a, b, step=1)
    with pytest.raises(ValueError, match="full"):
        lib.add_primitive(torch.zeros(2), step=2)
    lib.retire([a])
    # a is still the root of the active composite ab: its slot is not reused and ab still expands.
    with pytest.raises(ValueError, match="full"):
        lib.add_primitive(torch.zeros(2), step=2)
    actions, _ = lib.expand(torch.tensor([ab]))
    assert torch.equal(actions[0, 0], torch.tensor([0.0, -0.0]))
    lib.retire([ab])
    new = lib.add_primitive(torch.tensor([9.0, 9.0]), step=3)
    assert new in (a, ab) and lib.num_active == 3
    assert int(lib.created_step[new]) == 3


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda lib: lib.add_primitive(torch.zeros(3), step=0), r"shape \(2,\)"),
        (lambda lib: lib.add_primitive(torch.tensor([0.0, float("nan")]), step=0), "finite"),
        (lambda lib: lib.add_primitive(torch.zeros(2), step=-1), "step"),
        (lambda lib: lib.add_composite(0, 7, step=0), "inactive"),
        (lambda lib: lib.add_composite(0, 600, step=0), "in \\[0, 512\\)"),
        (lambda lib: lib.add_composite(0, 1, step=0, occurrences=float("inf")), "occurrences"),
        (lambda lib: lib.add_composite(0, 1, step=0) and lib.add_composite(0, 1, step=0), "already exists"),
        (lambda lib: lib.record(torch.tensor([0, 5])), "inactive"),
        (lambda lib: lib.record(torch.tensor([0.5])), "integer"),
        (lambda lib: lib.record(torch.tensor([0]), decay=1.5), "decay"),
        (lambda lib: lib.retire([0, 9]), "inactive"),
        (lambda lib: lib.expand(torch.tensor([-2])), "in \\[0"),
        (lambda lib: lib.set_occurrences([0], torch.tensor(-1.0)), "values"),
    ],
)
def test_errors_leave_library_unchanged(call, match):
    lib, _ = _lib()
    lib.record(torch.tensor([0, 1]))
    if "already" in match:
        lib.add_composite(0, 1, step=0)
    before = _snapshot(lib)
    with pytest.raises(ValueError, match=match):
        call(lib)
    _assert_unchanged(lib, before)


def test_max_length_enforced():
    lib, (a, b, _) = _lib(max_length=3)
    ab = lib.add_composite(a, b, step=0)
    aba = lib.add_composite(ab, a, step=0)
    before = _snapshot(lib)
    with pytest.raises(ValueError, match="max_length=3"):
        lib.add_composite(aba, b, step=0)
    _assert_unchanged(lib, before)


def test_constructor_validation():
    with pytest.raises(ValueError, match="action_dim"):
        SkillLibrary(0)
    with pytest.raises(ValueError, match="max_length"):
        SkillLibrary(2, max_length=0)
    with pytest.raises(ValueError, match="decay"):
        SkillLibrary(2, decay=0.0)


def test_state_dict_round_trip():
    lib, (a, b, c) = _lib()
    ab = lib.add_composite(a, b, step=4)
    lib.record(torch.tensor([a, ab, ab]))
    lib.retire([c])
    other = SkillLibrary(2)
    other.load_state_dict(lib.state_dict())
    _assert_unchanged(other, _snapshot(lib))
    assert other.skill_graph() == lib.skill_graph()
    td = other.data
    assert td.batch_size == torch.Size([512]) and td["active"].sum() == 3
    td["occurrences"][a] = 42.0  # a view on the buffers
    assert float(other.occurrences[a]) == 42.0


def test_graph_json_and_png(tmp_path):
    lib, (a, b, c) = _lib()
    ab = lib.add_composite(a, b, step=1)
    abc = lib.add_composite(ab, c, step=2)
    lib.record(torch.tensor([a, a, ab, abc]))
    graph = json.loads(lib.to_json(tmp_path / "g.json"))
    assert json.loads((tmp_path / "g.json").read_text()) == graph
    by_id = {n["id"]: n for n in graph["nodes"]}
    assert by_id[abc]["sequence"] == [a, b, c] and by_id[abc]["kind"] == "composite"
    assert by_id[a]["occurrences"] == pytest.approx(2 * 0.99**0 * 1.0)
    edges = {(e["source"], e["target"], e["kind"]) for e in graph["edges"]}
    assert edges == {
        (a, ab, "parent"),
        (b, ab, "continuation"),
        (ab, abc, "parent"),
        (c, abc, "continuation"),
    }
    plot_skill_graph(lib, tmp_path / "g.png")
    assert (tmp_path / "g.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no active skill"):
        plot_skill_graph(SkillLibrary(2), tmp_path / "empty.png")


def test_primitive_at_steps_through_a_skill():
    lib, (a, b, c) = _lib()
    abc = lib.add_composite(lib.add_composite(a, b, step=0), c, step=0)
    ids = torch.tensor([abc, a])
    steps = [lib.primitive_at(ids, j) for j in range(4)]
    assert [s[0].tolist() for s in steps] == [[a, a], [b, -1], [c, -1], [-1, -1]]
    torch.testing.assert_close(steps[1][1][0], lib.primitive_action[b])
    torch.testing.assert_close(steps[1][1][1], torch.zeros(2))
    expanded, _ = lib.expand(ids)  # the same actions as expand, position by position
    torch.testing.assert_close(torch.stack([s[1] for s in steps], 1), expanded[:, :4])


def test_nearest_primitive_refuses_non_finite_actions():
    lib, _ = _lib()
    with pytest.raises(ValueError, match="non-finite"):
        lib.nearest_primitive(torch.tensor([float("nan"), 0.0]))


def test_a_primitive_only_library_needs_no_room_for_composites():
    lib = SkillLibrary(2, max_skills=3, max_length=1)
    a = lib.add_primitive(torch.tensor([1.0, 0.0]), step=0)
    b = lib.add_primitive(torch.tensor([0.0, 1.0]), step=0)
    assert lib.sequence.shape == (3, 1) and lib.length[[a, b]].tolist() == [1, 1]
    with pytest.raises(ValueError, match="exceeds max_length=1"):
        lib.add_composite(a, b, step=0)
