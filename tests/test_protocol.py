"""The protocol YAML: what loads, and that anything else raises a ProtocolError saying where."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tem_continual import load_protocol
from tem_continual.errors import InvalidNameError, ProtocolError, TemContinualError
from tem_continual.names import check_name
from tem_continual.protocol import EnvSpec, protocol_from_mapping

ROOT = Path(__file__).resolve().parents[1]
MINIMAL = {"name": "t", "sequence": [{"name": "source"}]}


@pytest.mark.parametrize("name", ["paper", "paper-pose", "quick", "quick-markov"])
def test_shipped_protocols_load_with_the_four_named_environments(name: str) -> None:
    p = load_protocol(ROOT / "protocols" / f"{name}.yaml")
    assert [s.name for s in p.sequence] == ["source", "target1", "target2", "target3"]
    assert p.source.name == "source"
    assert p.env("target2").appearance.textures


@pytest.mark.parametrize("name", ["paper", "quick", "quick-markov", "quick-family-pose-short"])
def test_three_seed_protocols_are_their_one_seed_protocol_over_seeds_0_1_2(name: str) -> None:
    """So a three-seed table measures the same settings as the one-seed rows beside it."""
    one = load_protocol(ROOT / "protocols" / f"{name}.yaml")
    three = load_protocol(ROOT / "protocols" / f"{name}-3seeds.yaml")
    assert three.all_seeds == (0, 1, 2) and three.name == f"{name}-3seeds"
    same = dataclasses.replace(three, name=one.name, seeds=one.seeds, source_file=one.source_file)
    assert same == one


@pytest.mark.parametrize(
    ("markov", "name"), [("quick-markov", "quick-pose"), ("quick-family", "quick-family-pose")]
)
def test_the_pose_protocols_are_their_markov_one_with_the_pose_core_and_its_data(
    markov: str, name: str
) -> None:
    """So docs/results.md's comparison of the two runs is of the core and what it needs only:
    the family, the baseline and the seed are the Markov protocol's."""
    quick = load_protocol(ROOT / "protocols" / f"{markov}.yaml")
    pose = load_protocol(ROOT / "protocols" / f"{name}.yaml")
    m = pose.model
    assert (m.dynamics, m.pose_map, m.pose_hypotheses) == ("pose", 5000, 8)
    assert pose.data.source_transitions == 5000 and pose.evaluation.context == 8
    assert dataclasses.replace(m, dynamics="markov", pose_hypotheses=1) == quick.model
    differs = ("data", "model", "training", "adapt", "evaluation")
    same = dataclasses.replace(
        pose, name=quick.name, source_file=quick.source_file,
        **{key: getattr(quick, key) for key in differs},
    )  # fmt: skip
    assert same == quick


def test_the_aligned_protocol_is_the_main_job_with_the_aligned_core_and_nothing_else() -> None:
    """So docs/results.md's comparison with the main job is of the alignment recipe only."""
    main = load_protocol(ROOT / "protocols" / "quick-family-pose.yaml")
    aligned = load_protocol(ROOT / "protocols" / "quick-family-pose-aligned.yaml")
    cfg = aligned.training.phase1
    assert (cfg.align, cfg.align_epochs, cfg.align_freeze) == ("cosine", 8, True)
    assert aligned.family.looks == 64 and aligned.adapt.method == "decoder-fit"
    phase1 = dataclasses.replace(
        cfg, align=main.training.phase1.align, align_epochs=0, align_freeze=False
    )
    same = dataclasses.replace(
        aligned,
        name=main.name,
        source_file=main.source_file,
        family=dataclasses.replace(aligned.family, looks=16),
        training=dataclasses.replace(aligned.training, phase1=phase1),
        adapt=dataclasses.replace(aligned.adapt, method="zero-shot"),
        evaluation=dataclasses.replace(aligned.evaluation, unseen_looks=4),
    )
    assert same == main


def test_the_short_main_job_is_quick_family_pose_with_shorter_training_and_nothing_else() -> None:
    """So docs/results.md's comparison of the main job with quick-family-pose.yaml (which every
    earlier section of results 12 calls the main job) is of the training budget only."""
    full = load_protocol(ROOT / "protocols" / "quick-family-pose.yaml")
    short = load_protocol(ROOT / "protocols" / "quick-family-pose-short.yaml")
    p1, p2 = short.training.phase1, short.training.phase2
    assert (p1.epochs, p1.family_epochs, p2.epochs) == (2, 1, 12)
    assert "quick-family-pose-short.yaml" in (ROOT / "scripts" / "main.sh").read_text()
    training = dataclasses.replace(
        short.training,
        phase1=dataclasses.replace(p1, epochs=3, family_epochs=3),
        phase2=dataclasses.replace(p2, epochs=20),
    )
    same = dataclasses.replace(
        short, name=full.name, source_file=full.source_file, training=training
    )
    assert same == full


def test_quick_is_quick_pose_with_the_fine_tuned_chain_as_oh_full() -> None:
    """So quick-pose.yaml's measured source curve and TEM figures are quick.yaml's: only the
    oh_full reference (one Oh training fewer per target) differs."""
    quick = load_protocol(ROOT / "protocols" / "quick.yaml")
    pose = load_protocol(ROOT / "protocols" / "quick-pose.yaml")
    assert quick.baseline.oh_full == "finetuned" and pose.baseline.oh_full == "scratch"
    same = dataclasses.replace(
        pose,
        name=quick.name,
        source_file=quick.source_file,
        baseline=dataclasses.replace(pose.baseline, oh_full="finetuned"),
    )
    assert same == quick


def test_paper_pose_is_paper_with_the_measured_pose_core_and_oh_on_the_same_data() -> None:
    """So the run measures the recipe of docs/results.md section 9 (benchmarks/source_training.py
    --dynamics pose --transitions 50000 --phase1-epochs 2 --phase2-epochs 16 --context 16) and
    the paper's targets, Oh widths and fine-tuning; nothing else moves."""
    paper = load_protocol(ROOT / "protocols" / "paper.yaml")
    pose = load_protocol(ROOT / "protocols" / "paper-pose.yaml")
    m, t, b = pose.model, pose.training, pose.baseline
    assert (m.dynamics, m.pose_map, m.pose_hypotheses) == ("pose", 50_000, 1)
    assert (pose.data.source_transitions, pose.data.transitions) == (50_000, 5000)
    assert (t.phase1.epochs, t.phase2.epochs, pose.evaluation.context) == (2, 16, 16)
    assert b.history == 4 and [s.epochs for s in b.curriculum] == [1, 1, 1]
    assert [dataclasses.replace(s, epochs=0) for s in b.curriculum] == [
        dataclasses.replace(s, epochs=0) for s in paper.baseline.curriculum
    ]
    same = dataclasses.replace(
        pose,
        name=paper.name,
        source_file=paper.source_file,
        data=dataclasses.replace(pose.data, source_transitions=None),
        model=dataclasses.replace(m, dynamics="markov", pose_map=paper.model.pose_map),
        training=dataclasses.replace(
            t,
            phase1=dataclasses.replace(t.phase1, epochs=paper.training.phase1.epochs),
            phase2=dataclasses.replace(t.phase2, epochs=paper.training.phase2.epochs),
        ),
        baseline=dataclasses.replace(b, history=1, curriculum=paper.baseline.curriculum),
        evaluation=dataclasses.replace(pose.evaluation, context=1),
    )
    assert same == paper


def test_paper_protocol_has_the_papers_data_sizes() -> None:
    p = load_protocol(ROOT / "protocols" / "paper.yaml")
    assert p.data.transitions == 5000
    assert p.horizon("source") == 50
    assert p.horizon("target1") == 30


def test_unknown_key_is_an_error_naming_file_and_key_path(tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text(yaml.safe_dump({**MINIMAL, "data": {"transitons": 5}}))
    with pytest.raises(ProtocolError, match=r"p\.yaml: data\.transitons: unknown key"):
        load_protocol(f)


def test_bad_value_names_key_path_and_value(tmp_path: Path) -> None:
    f = tmp_path / "p.yaml"
    bad = {**MINIMAL, "sequence": [{"name": "s", "appearance": {"light": 999}}]}
    f.write_text(yaml.safe_dump(bad))
    with pytest.raises(
        ProtocolError, match=r"sequence\[0\]\.appearance\.light: must be at most 255"
    ):
        load_protocol(f)


def test_environment_names_that_could_escape_the_store_are_refused() -> None:
    for bad in ["../x", "a/b", ".hidden", "", "x" * 65, "a b"]:
        with pytest.raises(ProtocolError, match="not a valid environment name"):
            protocol_from_mapping({"name": "t", "sequence": [{"name": bad}]}, "f.yaml")


def test_duplicate_environment_names_are_refused() -> None:
    with pytest.raises(ProtocolError, match="duplicate environment name 'a'"):
        protocol_from_mapping({"name": "t", "sequence": [{"name": "a"}, {"name": "a"}]}, "f")


def test_a_target_cannot_take_the_name_of_a_generated_look() -> None:
    """unseenNN and <source>.lookNN name looks the family draws; a target so named would be
    trained and scored on the drawn look's appearance instead of its own."""
    seq = [{"name": "source"}, {"name": "unseen00"}]
    with pytest.raises(ProtocolError, match=r"sequence\[1\]\.name: 'unseen00' is the name of"):
        protocol_from_mapping(
            {"name": "t", "sequence": seq, "evaluation": {"unseen_looks": 1}}, "f"
        )
    assert protocol_from_mapping({"name": "t", "sequence": seq}, "f").env("unseen00")
    fam = [{"name": "source", "family": {"looks": 3}}, {"name": "source.look02"}]
    with pytest.raises(ProtocolError, match=r"'source\.look02' is the name of a generated look"):
        protocol_from_mapping({"name": "t", "sequence": fam}, "f")
    fam[1]["name"] = "source.look03"  # looks 1..M-1 only
    assert protocol_from_mapping({"name": "t", "sequence": fam}, "f").env("source.look03")


def test_protocol_names_that_could_leave_the_runs_folder_are_refused() -> None:
    for bad in ["/tmp/elsewhere", "", "../../..", "a\x00b", "a b"]:
        with pytest.raises(ProtocolError, match=r"f\.yaml: name: protocol name: .* not a valid"):
            protocol_from_mapping({**MINIMAL, "name": bad}, "f.yaml")


def test_a_source_name_too_long_for_its_family_is_refused_up_front() -> None:
    seq = [{"name": "s" * 60, "family": {"looks": 3}}]
    with pytest.raises(ProtocolError, match=r"f: sequence\[0\]\.name: too long for its family"):
        protocol_from_mapping({"name": "t", "sequence": seq}, "f")


def test_a_huge_integer_in_a_float_field_is_a_protocol_error() -> None:
    for raw in ({"data": {"turn_degrees": 10**400}}, {"training": {"phase1": {"lr": 10**400}}}):
        with pytest.raises(ProtocolError, match="expected a finite number"):
            protocol_from_mapping({**MINIMAL, **raw}, "f.yaml")


def test_an_unknown_key_with_a_newline_stays_on_one_line() -> None:
    with pytest.raises(ProtocolError) as err:
        protocol_from_mapping({**MINIMAL, "bad\nerror: forged": 1}, "f.yaml")
    assert "\n" not in str(err.value) and "unknown key" in str(err.value)


def test_a_training_window_longer_than_an_episode_is_refused_naming_the_key() -> None:
    short = {"explore": {"episode_steps": 8}}
    cases = [
        ({"training": {"phase2": {"unroll": 9}}}, r"training\.phase2: a training window of 9"),
        (
            {
                "baseline": {
                    "curriculum": [{"steps": 6, "epochs": 1, "lr": 1e-3, "batch_size": 8}],
                    "history": 4,
                },
                "evaluation": {"context": 4},
            },
            r"baseline\.curriculum\[0\]\.steps: a training window of 9",
        ),
    ]
    for extra, match in cases:
        with pytest.raises(ProtocolError, match=match):
            protocol_from_mapping({**MINIMAL, "data": short, **extra}, "f.yaml")
    assert protocol_from_mapping({**MINIMAL, "data": short, "training": {"phase2": {"unroll": 8}}})


def test_adaptation_asking_for_more_target_data_than_d_t_holds_is_refused_up_front() -> None:
    data = {"transitions": 64}
    cases = [
        ({"method": "dynamics", "transitions": 65}, r"adapt\.transitions: 65 is more than"),
        ({"method": "paper", "target_observations": 100}, r"adapt\.target_observations: 100"),
    ]
    for adapt_cfg, match in cases:
        with pytest.raises(ProtocolError, match=match):
            protocol_from_mapping({**MINIMAL, "data": data, "adapt": adapt_cfg}, "f.yaml")
    ok = {**MINIMAL, "data": data, "adapt": {"method": "dynamics", "transitions": 64}}
    assert protocol_from_mapping(ok, "f.yaml").adapt.transitions == 64


def test_options_a_method_cannot_honour_are_refused() -> None:
    cases = [
        ({"adapt": {"method": "colour", "init": "random"}}, "init: 'random' with colour maps"),
        ({"adapt": {"method": "dynamics", "transitions": 4, "head": "colour", "init": "random"}},
         "init: 'random' with colour maps"),
        ({"training": {"phase2": {"unroll": 5, "unroll_max": 2}}}, "unroll_max: 2 is below"),
    ]  # fmt: skip
    for extra, match in cases:
        with pytest.raises(ProtocolError, match=match):
            protocol_from_mapping({**MINIMAL, **extra}, "f.yaml")


def test_a_context_shorter_than_the_oh_history_is_refused() -> None:
    with pytest.raises(ProtocolError, match=r"evaluation\.context: 1 observed frames are fewer"):
        protocol_from_mapping({**MINIMAL, "baseline": {"history": 4}}, "f.yaml")
    ok = {**MINIMAL, "baseline": {"history": 4}, "evaluation": {"context": 4}}
    assert protocol_from_mapping(ok, "f.yaml").baseline.history == 4


def test_missing_file_and_broken_yaml_are_protocol_errors(tmp_path: Path) -> None:
    with pytest.raises(ProtocolError, match="no such protocol file"):
        load_protocol(tmp_path / "nope.yaml")
    f = tmp_path / "broken.yaml"
    f.write_text("name: [unclosed\n")
    with pytest.raises(ProtocolError, match="not valid YAML"):
        load_protocol(f)


def test_env_spec_round_trips_through_its_dict_and_hash_ignores_the_name() -> None:
    p = protocol_from_mapping(MINIMAL, "f")
    spec = p.source
    assert EnvSpec.from_dict(spec.to_dict()) == spec
    renamed = EnvSpec.from_dict({**spec.to_dict(), "name": "other"})
    assert renamed.spec_hash() == spec.spec_hash()


def test_settings_hash_changes_with_the_named_section_only() -> None:
    a = protocol_from_mapping(MINIMAL, "f")
    b = protocol_from_mapping({**MINIMAL, "adapt": {"lr": 0.5}}, "f")
    assert a.settings_hash("data", "model") == b.settings_hash("data", "model")
    assert a.settings_hash("adapt") != b.settings_hash("adapt")


def test_source_transitions_sizes_the_source_d_t_only_and_unset_changes_no_hash() -> None:
    base = {"name": "p", "sequence": [{"name": "source"}, {"name": "target1"}],
            "data": {"transitions": 300}}  # fmt: skip
    plain = protocol_from_mapping(base, "f")
    assert plain.transitions_of("source") == plain.transitions_of("target1") == 300
    bigger = {**base, "data": {"transitions": 300, "source_transitions": 900}}
    p = protocol_from_mapping(bigger, "f")
    assert (p.transitions_of("source"), p.transitions_of("target1")) == (900, 300)
    assert p.settings_hash("data") != plain.settings_hash("data")
    unset = protocol_from_mapping({**base, "data": {"transitions": 300,
                                                   "source_transitions": None}}, "f")  # fmt: skip
    assert unset.settings_hash("data") == plain.settings_hash("data")
    pose = {**bigger, "model": {"dynamics": "pose", "pose_map": 900}}
    assert protocol_from_mapping(pose, "f").model.pose_map == 900
    with pytest.raises(ProtocolError, match=r"pose_map: 901 .*data\.source_transitions: 900"):
        protocol_from_mapping({**pose, "model": {"dynamics": "pose", "pose_map": 901}}, "f")
    with pytest.raises(ProtocolError, match=r"data\.source_transitions"):
        protocol_from_mapping({**base, "data": {"source_transitions": 0}}, "f")


@settings(max_examples=60, deadline=None)
@given(
    transitions=st.integers(-5, 400),
    history=st.integers(-2, 6),
    context=st.integers(-2, 6),
    pose_map=st.integers(0, 500),
)
def test_with_changes_refuses_exactly_what_the_protocol_file_refuses(
    transitions: int, history: int, context: int, pose_map: int
) -> None:
    """A benchmark flag or CLI option changes whole sections; the result is the protocol the
    edited file would load to, or the file's ProtocolError naming the key, never a protocol no
    file could give."""
    base = {"name": "p", "sequence": [{"name": "source"}, {"name": "target1"}],
            "data": {"transitions": 300},
            "model": {"dynamics": "pose", "pose_map": 200}}  # fmt: skip
    p = protocol_from_mapping(base, "f.yaml")
    edited = {**base, "data": {"transitions": transitions},
              "model": {"dynamics": "pose", "pose_map": pose_map},
              "baseline": {"history": history}, "evaluation": {"context": context}}  # fmt: skip
    try:
        want = protocol_from_mapping(edited, "f.yaml")
    except ProtocolError:
        want = None
    try:
        got = p.with_changes(
            data=dataclasses.replace(p.data, transitions=transitions),
            model=dataclasses.replace(p.model, pose_map=pose_map),
            baseline=dataclasses.replace(p.baseline, history=history),
            evaluation=dataclasses.replace(p.evaluation, context=context),
        )
    except ProtocolError as exc:
        assert want is None, f"refused what the file loads: {exc}"
        assert str(exc).startswith("f.yaml: ") and len(str(exc)) > len("f.yaml: ")
        return
    assert got == want


yaml_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True),
    st.text(max_size=8),
)
yaml_values = st.recursive(
    yaml_scalars,
    lambda kids: st.one_of(
        st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=12), kids, max_size=4)
    ),
    max_leaves=20,
)
keys = st.sampled_from(
    [
        "name",
        "seed",
        "scenario",
        "sequence",
        "data",
        "model",
        "training",
        "baseline",
        "adapt",
        "evaluation",
        "appearance",
        "textures",
        "light",
        "transitions",
        "horizon",
        "phase1",
        "epochs",
        "method",
        "curriculum",
        "steps",
        "lr",
        "batch_size",
    ]
)
protocol_like = st.recursive(
    yaml_scalars,
    lambda kids: st.one_of(st.lists(kids, max_size=3), st.dictionaries(keys, kids, max_size=5)),
    max_leaves=25,
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(yaml_values, protocol_like))
def test_any_mapping_either_loads_or_raises_a_protocol_error(data: object) -> None:
    try:
        protocol_from_mapping(data, "fuzz.yaml")
    except ProtocolError as exc:
        assert str(exc).startswith("fuzz.yaml: ")


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=200))
def test_any_yaml_text_either_loads_or_raises_a_protocol_error(tmp_path_factory, text: str) -> None:
    f = tmp_path_factory.mktemp("p") / "p.yaml"
    f.write_text(text, encoding="utf-8")
    try:
        load_protocol(f)
    except ProtocolError as exc:
        assert str(f) in str(exc)


@given(st.text(max_size=80))
def test_check_name_accepts_exactly_the_documented_pattern(name: str) -> None:
    import re

    ok = re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", name) is not None
    try:
        assert check_name(name) == name and ok
    except InvalidNameError as exc:
        assert not ok and isinstance(exc, TemContinualError)
