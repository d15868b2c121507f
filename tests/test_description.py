"""The tentacle description's checks: every bad value is one DescriptionError naming the file,
the line, the table and the key, before anything runs; the same controller rules as a node's
config write; reading linear in the segments, and sizes beyond the limit refused at once."""

import doctest
import time

import numpy as np
import pytest

import segment
import sims
import tentacle
import transport
from tentacle import MAX_POPULATION_INDEX, MAX_SEGMENTS, DescriptionError, read_segment_config, read_tentacle

GOOD = """name = "two"
tip_payload_kg = 0.01

[[segment]]
length_m = 0.1
mass_kg = 0.03
range_deg = [-35, 35]
plant = { population_seed = 1 }

[[segment]]
length_m = 0.08
twist_deg = 90
mass_kg = 0.02
range_deg = [-35, 35]
controller = { bm = 90.0 }
"""


def write(tmp_path, text, name="t.toml", encoding="utf-8"):
    path = tmp_path / name
    path.write_text(text, encoding=encoding)
    return path


@pytest.mark.parametrize("old, new, message", [
    # the cases: each ran, NaN or crashed later
    ("twist_deg = 90", "twist_deg = 1e300", r"line 12: segment 1: twist_deg: must be at most 3600 deg"),
    ("bm = 90.0 }", "bm = 90.0, a1m = 4e6 }",
     r"line 15: segment 1: controller.a1m: a1m = 4e\+06, a2m = 460: the reference model is unstable at dt = 0.001 s"),
    ("population_seed = 1 }", "population_index = 3 }", r"line 8: segment 0: plant.population_index: needs "
                                                        "population_seed"),
    ("population_seed = 1 }", "fit_segment = 3 }", r"line 8: segment 0: plant.fit_segment: needs fit_file"),
    ("length_m = 0.08", "length_m = 1e20", r"line 11: segment 1: length_m: must be at most 10 m, got 1e\+20"),
    ("population_seed = 1 }", "population_seed = 1, population_index = 1000000000 }",
     rf"line 8: segment 0: plant.population_index: must be an integer in 0..{MAX_POPULATION_INDEX}"),
    # physical bounds, float32, types
    ("population_seed = 1 }", "population_seed = 1, population_index = 1.5 }", r"population_index: must be an int"),
    ("population_seed = 1 }", "population_seed = -1 }", r"plant.population_seed: must be an integer in 0..4294967295"),
    ("mass_kg = 0.02", "mass_kg = 1e3", r"line 13: segment 1: mass_kg: must be at most 100 kg"),
    ("tip_payload_kg = 0.01", "tip_payload_kg = 1e3", r"line 2: tip_payload_kg: must be at most 100 kg"),
    ("mass_kg = 0.03", "mass_kg = 0.03\nstiffness_nm_per_rad = 1e7", r"line 7: segment 0: stiffness_nm_per_rad: must "
                                                                     "be at most 1e\\+06"),
    ('name = "two"', 'name = "two"\ngravity_m_s2 = [0, 0, 981]', r"line 2: gravity_m_s2: \|g\| = 981 m/s\^2"),
    ('name = "two"', 'name = "two"\ngravity_m_s2 = [0, 0, 1e300]', r"line 2: gravity_m_s2: must be 3 finite"),
    ("length_m = 0.08", "length_m = 1" + "0" * 400, r"length_m: must be at most 10 m, got an integer of 401 digits"),
    ("population_seed = 1 }", "a1 = 1e39 }", r"segment 0: plant.a1: must be within \+/- 3.4e\+38 \(the loops run in "
                                             "float32\\)"),
    ("population_seed = 1 }", "a1 = -5.0 }", r"line 8: segment 0: plant.a1: a1 must be > 0"),
    ("population_seed = 1 }", "a1 = 1e-46 }", r"segment 0: stiffness_nm_per_rad: the float32 geometry's inertia is not "
                                              "finite"),
    ("bm = 90.0 }", "bm = 90.0, a2m = 3000 }", r"controller.a2m: a1m = 4000, a2m = 3000: the reference model is "),
    ("bm = 90.0 }", "bm = 90.0, gamma_paper = 1e3 }", r"controller.gamma_paper: gamma_paper = 1000 is outside"),
    ("bm = 90.0 }", "bm = 90.0, theta_init = 20 }", r"controller.theta_init: must lie within \[theta_min, theta_max\]"),
    ("bm = 90.0 }", "bm = 90.0, theta_min = 5, theta_max = 1, theta_init = 3 }",
     r"controller.theta_max: theta_max = 1 is below theta_min = 5"),
    ("bm = 90.0 }", "bm = 90.0, hold_s = 20 }", r"controller.hold_s: hold_s = 20 is outside \[0, 10\]"),
    ("plant = { population_seed = 1 }", "plant = 3", r"line 8: segment 0: plant: must be a table, got int"),
    ("population_seed = 1 }", 'fit_file = 3 }', r"segment 0: plant.fit_file: must be a file name"),
    ("population_seed = 1 }", 'population_seed = 1, fit_file = "f.toml" }', r"plant.fit_file: give population_seed "
                                                                            "or fit_file, not both"),
    ("range_deg = [-35, 35]\nplant", "range_deg = [-35, 1e300]\nplant", r"line 7: segment 0: range_deg: must be "
                                                                       r"\[low, high\]"),
])
def test_a_bad_value_is_one_line_naming_the_file_table_and_key(tmp_path, old, new, message):
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(DescriptionError, match=message) as info:
        read_tentacle(path)
    text = str(info.value)
    assert text.startswith(str(path)) and "\n" not in text
    assert isinstance(info.value, ValueError)


def test_a_byte_order_mark_is_accepted(tmp_path):
    plain = read_tentacle(write(tmp_path, GOOD))
    marked = read_tentacle(write(tmp_path, GOOD, "bom.toml", encoding="utf-8-sig"))
    assert (tmp_path / "bom.toml").read_bytes().startswith(b"\xef\xbb\xbf")
    np.testing.assert_array_equal(plain.lengths_m, marked.lengths_m)
    np.testing.assert_array_equal(np.asarray(plain.plants.a1), np.asarray(marked.plants.a1))


FIT_HEAD = "[reference_model]\na1m = 4000.0\na2m = 460.0\n\n"


@pytest.mark.parametrize("body, message", [
    ("[segments]\n4 = 1\n", r"segments.4 must be a table"),
    ("[segments.x]\na1 = 1.0\n", r"segments.x: the segment id must be an integer"),
    ("[segments.4]\na1 = 4000.0\na2 = 460.0\nb = 100.0\ndelay_s = 'soon'\n", r"segments.4.delay_s must be a finite"),
    ("[segments.4]\na1 = 4000.0\na2 = 460.0\n", r"segments.4 lacks b, delay_s"),
    ("[segments.4]\na1 = -4000.0\na2 = 460.0\nb = 100.0\ndelay_s = 0.05\n", r"segments.4: a1 must be > 0"),
])
def test_a_bad_fit_file_entry_is_a_value_error_naming_the_file_and_entry(tmp_path, body, message):
    fit = write(tmp_path, FIT_HEAD + body, "fit.toml")
    with pytest.raises(ValueError, match=message) as info:
        read_segment_config(fit)
    assert str(fit) in str(info.value)
    desc = write(tmp_path, GOOD.replace("population_seed = 1 }", 'fit_file = "fit.toml" }', 1))
    with pytest.raises(DescriptionError, match=rf"line 8: segment 0: plant.fit_file: .*fit.toml: {message}"):
        read_tentacle(desc)


def test_a_fit_file_with_a_byte_order_mark_is_read_once_for_all_its_segments(tmp_path):
    fit = FIT_HEAD + "[segments.4]\na1 = 4500.0\na2 = 500.0\nb = 120.0\ndelay_s = 0.05\n"
    write(tmp_path, fit, "fit.toml", encoding="utf-8-sig")
    desc = GOOD.replace("population_seed = 1 }", 'fit_file = "fit.toml" }', 1).replace(
        "controller = { bm = 90.0 }", 'plant = { fit_file = "fit.toml", fit_segment = 4, b = 110.0 }', 1)
    t = read_tentacle(write(tmp_path, desc))
    np.testing.assert_allclose(np.asarray(t.plants.a1), [4500.0, 4500.0])
    np.testing.assert_allclose(np.asarray(t.plants.b), [120.0, 110.0])  # a value given overrides the fit


def test_population_draws_are_the_per_segment_draws(tmp_path):
    """Each seed is drawn once, for its largest index; every segment gets what a draw of its
    own would give it."""
    picks = [(5, 3), (7, 0), (5, 0), (7, 2), (5, 3)]
    text = "".join(f"\n[[segment]]\nlength_m = 0.1\nmass_kg = 0.03\nrange_deg = [-10, 10]\n"
                   f"plant = {{ population_seed = {s}, population_index = {k} }}\n" for s, k in picks)
    t = read_tentacle(write(tmp_path, text))
    for i, (seed, index) in enumerate(picks):
        own = sims.sample_population(index + 1, seed=seed)
        for field in sims.PlantParams._fields:
            assert float(np.asarray(getattr(t.plants, field))[i]) == float(np.asarray(getattr(own, field))[index])


def test_the_default_stiffness_is_the_dynamics_default(tmp_path):
    rng = np.random.default_rng(0)
    n = 40
    lengths, masses = rng.uniform(0.05, 0.15, n), rng.uniform(0.01, 0.05, n)
    text = 'tip_payload_kg = 0.02\ngravity_m_s2 = [0.0, 3.0, 9.0]\n' + "".join(
        f"\n[[segment]]\nlength_m = {float(length)!r}\nmass_kg = {float(mass)!r}\nrange_deg = [-5, 5]\n"
        f"plant = {{ population_seed = {i} }}\n"
        for i, (length, mass) in enumerate(zip(lengths, masses)))
    t = read_tentacle(write(tmp_path, text))
    # the definition, summed term by term: the moment of the masses each segment carries, and
    # at least the stiffness that gives its own mass its identified a1
    tip_mass = np.append(masses[1:], 0.02)
    carried = np.array([sum(tip_mass[k] * lengths[i:k + 1].sum() for k in range(i, n)) for i in range(n)])
    own = np.asarray(t.plants.a1) * masses * lengths**2 / 20.0
    want = np.maximum(tentacle.STIFFNESS_MARGIN * np.hypot(3.0, 9.0) * carried, own)
    np.testing.assert_allclose(t.stiffness_nm_per_rad, want, rtol=1e-12)
    np.testing.assert_allclose(tentacle.default_stiffness(lengths, masses, 0.02, np.asarray(t.plants.a1),
                                                          [0.0, 3.0, 9.0]), want, rtol=1e-12)


def many_segments(n: int) -> str:
    """``n`` segments drawn from one seed (one population of n) and explicit controllers."""
    return "tip_payload_kg = 0.01\n" + "".join(
        f"\n[[segment]]\nlength_m = 0.01\ntwist_deg = {90 * (i % 4)}\nmass_kg = 0.001\nrange_deg = [-10, 10]\n"
        f"plant = {{ population_seed = 0, population_index = {i} }}\ncontroller = {{ bm = 100.0 }}\n"
        for i in range(n))


def test_a_description_of_the_most_segments_reads_in_linear_time(tmp_path):
    path = write(tmp_path, many_segments(MAX_SEGMENTS))
    start = time.perf_counter()
    t = read_tentacle(path)
    assert time.perf_counter() - start < 60.0  # catches a hang or a quadratic pass, not a timing (about 0.5 s)
    assert len(t.lengths_m) == MAX_SEGMENTS and np.all(np.isfinite(t.stiffness_nm_per_rad))
    np.testing.assert_array_equal(np.asarray(t.plants.a1), np.asarray(sims.sample_population(MAX_SEGMENTS, 0).a1))


def test_ten_thousand_segments_are_refused_at_once(tmp_path):
    path = write(tmp_path, many_segments(10_000))
    start = time.perf_counter()
    with pytest.raises(DescriptionError, match=rf"10000 segments; a description has at most {MAX_SEGMENTS}"):
        read_tentacle(path)
    assert time.perf_counter() - start < 30.0  # before parsing: catches a hang, not a timing
    inline = "segment = [" + ", ".join(["{ length_m = 0.1, mass_kg = 0.01, range_deg = [-5, 5] }"]
                                       * (MAX_SEGMENTS + 1)) + "]\n"
    with pytest.raises(DescriptionError, match=rf"{MAX_SEGMENTS + 1} segments"):
        read_tentacle(write(tmp_path, inline, "inline.toml"))
    with pytest.raises(segment.ParameterError, match="n_segments"):
        tentacle.resize(read_tentacle(), MAX_SEGMENTS + 1)


def test_the_config_rule_is_the_reference_models_eigenvalues_and_bounds():
    finder, runner = doctest.DocTestFinder(), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    for test in finder.find(segment.check_controller_config, "check_controller_config", globs={}):
        runner.run(test)
    assert runner.summarize(verbose=False).failed == 0
    rng = np.random.default_rng(1)
    for a1m, a2m, dt in zip(10 ** rng.uniform(0, 8, 500), 10 ** rng.uniform(-1, 4.5, 500), 10 ** rng.uniform(-4, -2, 500)):
        step = np.array([[1 - 0.5 * a1m * dt * dt, dt - 0.5 * a2m * dt * dt], [-a1m * dt, 1 - a2m * dt]])
        assert segment.reference_model_stable(a1m, a2m, dt) == (np.max(np.abs(np.linalg.eigvals(step))) < 1.0)
    for name, (low, high, inclusive) in segment.CONFIG_BOUNDS.items():
        assert transport.CONFIG_BOUNDS[name] == (low, high, inclusive)  # the wire carries what the rule accepts
        with pytest.raises(segment.ParameterError, match=name):
            segment.check_controller_config({name: high * 2 + 1}, 1e-3)


class _Query:
    """What :meth:`SegmentNode.on_config` reads of a zenoh query, and what it answers."""

    key_expr = "k"

    def __init__(self, data: bytes):
        self.payload = type("Payload", (), {"to_bytes": lambda _: data})()
        self.errors = []

    def reply(self, key, payload):
        raise AssertionError("the config was applied")

    def reply_err(self, message):
        self.errors.append(message)


def test_a_node_refuses_the_reference_model_a_description_refuses(tmp_path):
    from tentacle.deploy import SegmentNode, hosted_params

    t = tentacle.resize(read_tentacle(), 1)
    node = SegmentNode("t", [0], *hosted_params(t, [0]))
    applied = node.config(0)
    query = _Query(transport.encode_config(0, 0, 0, applied._replace(op=transport.CONFIG_WRITE, a1m=4e6)))
    node.on_config(0, query)
    assert len(query.errors) == 1 and "a1m = 4e+06, a2m = 460: the reference model is unstable" in query.errors[0]
    with pytest.raises(DescriptionError, match=r"a1m = 4e\+06, a2m = 460: the reference model is unstable"):
        read_tentacle(write(tmp_path, GOOD.replace("bm = 90.0 }", "bm = 90.0, a1m = 4e6 }")))
