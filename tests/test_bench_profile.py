"""experiments.bench: the device profile's trace summary counts what ran, a real trace of this backend parses, and the
benches' summaries of plan and plan_batch runs say where the time went."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import pytest

from experiments.bench.device_profile import _busy_us, profile_calls, summarise_trace


def test_busy_time_is_the_union_of_the_intervals():
    assert _busy_us([]) == 0.0
    assert _busy_us([(0, 2), (1, 3), (5, 6), (5.5, 5.7)]) == pytest.approx(4.0)
    assert _busy_us([(5, 6), (0, 10)]) == pytest.approx(10.0)


def test_a_device_trace_is_summarised_per_call_with_its_matrix_products():
    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
            {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}}]
    host = [{"ph": "X", "pid": 1, "ts": 0, "dur": 100, "name": "PjitFunction(device_plan)"}]
    dev = [{"ph": "X", "pid": 2, "ts": 10, "dur": 4, "name": "loop_add_fusion", "args": {"hlo_op": "add_fusion"}},
           {"ph": "X", "pid": 2, "ts": 12, "dur": 4, "name": "sm90_xmma_gemm_f32f32", "args": {}},
           {"ph": "X", "pid": 2, "ts": 30, "dur": 2, "name": "loop_add_fusion", "args": {"hlo_op": "add_fusion"}}]
    s = summarise_trace(meta + host + dev, calls=2, wall_s=0.001)
    assert s["source"] == "device: /device:GPU:0"
    assert s["kernels_per_call"] == 1.5 and s["distinct_kernels"] == 2
    assert s["busy_ms_per_call"] == pytest.approx(8e-3 / 2)  # [10, 16] and [30, 32]
    assert s["kernel_ms_per_call"] == pytest.approx(10e-3 / 2)
    assert s["gemm_kernels_per_call"] == 0.5 and s["gemm_ms_per_call"] == pytest.approx(2e-3)
    assert s["wall_ms_per_call"] == pytest.approx(0.5)
    assert s["dispatch_ms_per_call"] == pytest.approx(0.05)  # the host's PjitFunction event, 100 us over 2 calls
    assert [r["name"] for r in s["top"]] == ["loop_add_fusion", "sm90_xmma_gemm_f32f32"]
    assert s["top"][0]["count"] == 2 and s["top"][0]["hlo_op"] == "add_fusion"


def test_a_trace_of_this_backend_names_the_ops_of_the_traced_calls(tmp_path):
    f = jax.jit(lambda x: jnp.sin(x) @ x + 1.0)
    x = jnp.ones((64, 64))
    events, n, wall = profile_calls([lambda: f(x)], 2, str(tmp_path))
    s = summarise_trace(events, n, wall)
    assert n == 2 and wall > 0
    assert s["kernels_per_call"] >= 1 and s["busy_ms_per_call"] > 0
    assert s["busy_ms_per_call"] <= s["wall_ms_per_call"] * 1.5  # the kernels ran within the calls
    assert any("sin" in (r["hlo_op"] or r["name"]) for r in s["top"]), s["top"]
    # the host's dispatch events of the traced calls are found; the profiler's own events cost time, so a tiny call's
    # dispatch event can outlast the wall time measured around it (0.22 against 0.18 ms in one fresh-clone run)
    assert 0 < s["dispatch_ms_per_call"] <= 2 * s["wall_ms_per_call"] + 0.1


def test_kernels_are_traced_back_to_the_stage_and_line_that_made_them():
    """`hlo_sites` reads a compiled module's stack frames. For `certify.states_vectors` (a vmap of `state_vectors`)
    the stages are the named functions below it, its own lambda skipped, and every site is a real line of this
    package, in the function it names."""
    import pathlib

    from experiments.bench.device_profile import hlo_sites
    from gadget_jax.check import certify
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene.files import load_problems

    panda = load_robot("panda")
    p = load_problems("data/testsets/panda_shelf.json.gz", panda)[0]
    arrays, allow, _ = certify._inputs(panda, p.scene, p.allowed_contacts)
    qs = jnp.zeros((4, panda.dof), jnp.float32)
    sites = hlo_sites(jax.jit(lambda x: certify.states_vectors(panda, arrays, allow, x)).lower(qs).compile().as_text())
    stages = {st for st, _ in sites.values()}
    assert any(st.startswith("state_vectors") for st in stages), stages
    assert not any("<lambda>" in st.split(" > ")[0] for st in stages), stages
    root = pathlib.Path("gadget_jax")
    for _, site in {v for v in sites.values() if v[1] != "other"}:
        file, func, line = site.rsplit(":", 2)
        lines = (root / file).read_text().splitlines()
        assert 1 <= int(line) <= len(lines), site
        assert f"def {func.split('.')[-1]}" in (root / file).read_text() or "<lambda>" in func, site


def test_batched_benches_take_the_families_queries_in_turn_and_cycle_a_short_family():
    from experiments.bench.device_latency import in_turn

    assert in_turn([["a0", "a1", "a2"], ["b0"]], 6) == ["a0", "b0", "a1", "b0", "a2", "b0"]
    assert in_turn([["a0", "a1"], ["b0", "b1"]], 5) == ["a0", "b0", "a1", "b1", "a0"]


def test_a_guided_entry_s_stages_are_named_below_its_function_not_its_wrapper(tiny_model, arm2):
    """Through a `guided_jit` entry (`denoise`) the trace passes its wrapper's frames (`GuidedJit.lower`), which are no
    stage: the stages are the functions below `denoise`."""
    from experiments.bench.device_profile import hlo_sites
    from gadget_jax.perception.voxels import VoxelSet
    from gadget_jax.sampling.cbf import GuideParams
    from gadget_jax.sampling.reverse import SamplerConfig, denoise

    vox = VoxelSet(points=jnp.zeros((64, 3)), mask=jnp.arange(64) < 4, voxel_size=0.03)
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=2, cbf_iters=1, cbf_field=True, num_steps=2, cbf_last_steps=1)
    text = denoise.lower(tiny_model.params, arm2, vox, jnp.asarray([0.3, -0.5]), jnp.asarray([-1.2, 1.0]),
                         jax.random.key(0), GuideParams.create(), cfg).compile().as_text()
    stages = {st for st, _ in hlo_sites(text).values()}
    assert not any("GuidedJit" in st for st in stages), stages
    assert "_reverse_scans > _cbf_update" in stages, stages


def test_plans_profile_summarises_the_traced_calls_stage_medians():
    """`device_profile --plan`: the stage medians (ms) of the traced `plan` calls, the stages that served them, and the
    loop chunks their device call takes on this backend (`single_query_chunks`)."""
    import dataclasses

    from experiments.bench.device_profile import _plan_summary
    from gadget_jax.sampling.device_plan import single_query_chunks

    rows = [{"status": "SUCCESS", "source": "diffusion", "voxelize_s": 0.002, "sample_s": 0.030},
            {"status": "SUCCESS", "source": "repaired", "voxelize_s": 0.004, "sample_s": 0.020},
            {"status": "SUCCESS", "source": "diffusion", "voxelize_s": 0.003, "sample_s": 0.025}]
    s = _plan_summary(rows)
    assert s["plan_stage_median_ms"] == pytest.approx({"voxelize_s": 3.0, "sample_s": 25.0})
    assert s["plan_sources"] == ["diffusion", "repaired"] and s["plan_calls"] == 3
    assert s["single_chunks_in_effect"] == dataclasses.asdict(single_query_chunks())


def test_the_latency_bench_s_forms_set_the_library_s_switches_and_refuse_unknown_ones(monkeypatch):
    """`device_latency.use_frames`, `use_local` and `use_unroll` set the process-wide form the library reads when it
    traces (the spheres' frames, the primitives' frames, the reverse loops), and refuse a form they do not know,
    naming the allowed ones."""
    from experiments.bench import device_latency as dl
    from gadget_jax.check import field, geometry
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.robot import arm
    from gadget_jax.sampling import reverse

    cases = ((dl.use_frames, arm, "SPHERE_FRAMES", "runs", "runs"), (dl.use_local, geometry, "LOCAL_FORM",
             "elementwise", "elementwise"), (dl.use_unroll, reverse, "UNROLL", "steps", "steps"),
             (dl.use_unroll, reverse, "UNROLL", "loops", False), (dl.use_fieldread, field, "FIELD_READ", "block", "block"))
    try:
        for use, mod, name, form, value in cases:
            monkeypatch.setattr(mod, name, getattr(mod, name))  # restored at the end
            use(form)
            assert getattr(mod, name) == value, (name, form)
            with pytest.raises(ConfigurationError, match="allowed"):
                use("nope")
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert arm.SPHERE_FRAMES == "gather" and geometry.LOCAL_FORM == "matmul" and reverse.UNROLL is False
    assert field.FIELD_READ == "corners"


def test_a_plan_batch_run_says_where_its_wall_went():
    """`bench.plan.batch_walls`: the device calls' wall (the largest sample stage), the longest host stages of one
    query, and the slowest queries first, with their sources."""
    import types

    from experiments.bench.plan import SLOWEST, batch_walls

    def plan(source, total, sample, repair=0.0, fallback=0.0):
        return types.SimpleNamespace(source=source, status=types.SimpleNamespace(name="SUCCESS"),
                                     timings={"total_s": total, "sample_s": sample, "repair_s": repair,
                                              "fallback_s": fallback, "shortcut_s": 0.01})

    res = [plan("diffusion", 1.0, 0.9), plan("fallback", 4.0, 0.9, repair=0.5, fallback=2.5),
           plan("repaired", 2.0, 0.9, repair=0.8), plan("diffusion", 1.0, 0.7), plan("diffusion", 0.9, 0.9)]
    w = batch_walls(res)
    assert w["device_calls_s"] == 0.9 and w["host_stages_max_s"] == pytest.approx(3.01)
    assert [r["index"] for r in w["slowest"]] == [1, 2, 0][:SLOWEST]
    assert w["slowest"][0]["source"] == "fallback" and w["slowest"][0]["fallback_s"] == 2.5
    assert batch_walls([]) == {"device_calls_s": 0.0, "host_stages_max_s": 0.0, "slowest": []}


def test_the_programs_of_a_multi_call_entry_are_recorded_and_their_kernels_mapped_by_module():
    """`Recorder` keeps the first call's arguments of each wrapped function (and restores them on exit);
    `program_sites` maps a kernel by its (module, op) pair, so two programs' ops of one name keep their own sites."""
    import types

    from experiments.bench.device_profile import Recorder, program_sites
    from gadget_jax.robot import arm
    from gadget_jax.robot.arm import load_robot

    panda = load_robot("panda")
    def spheres(q):
        return arm.fk_spheres(panda, q)

    def tcp(q):
        return arm.fk_tcp(panda, q)

    ns = types.SimpleNamespace(spheres=jax.jit(spheres), tcp=jax.jit(tcp))  # modules jit_spheres and jit_tcp
    original = ns.spheres
    q = jnp.zeros(panda.dof, jnp.float32)
    with Recorder(ns, ("spheres", "tcp")) as rec:
        ns.spheres(q), ns.spheres(q + 1.0), ns.tcp(q)
        assert ns.spheres is not original
    assert ns.spheres is original and sorted(rec.calls) == ["spheres", "tcp"]
    assert float(rec.calls["spheres"][0][0][0]) == 0.0  # the first call's arguments
    texts = rec.compiled_texts()
    sites = program_sites(texts)
    modules = {k[0] for k in sites if isinstance(k, tuple)}
    assert len(modules) == 2, modules
    picks = {}
    for m in modules:  # one mapped op of each program
        op, where = next((k[1], v) for k, v in sites.items() if isinstance(k, tuple) and k[0] == m and v[1] != "other")
        picks[m] = (op, where)
    meta = [{"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}}]
    dev = [{"ph": "X", "pid": 2, "ts": 10 * i, "dur": 1, "name": op, "args": {"hlo_op": op, "hlo_module": m}}
           for i, (m, (op, _)) in enumerate(picks.items())]
    s = summarise_trace(meta + dev, calls=1, wall_s=0.001, sites=sites)
    assert {r["where"] for r in s["by_site"]} == {w[1] for _, w in picks.values()}


def test_plan_batch_rows_report_the_call_of_median_wall(monkeypatch):
    """`bench.plan.run_plan_batches` times several calls after its warm one and reports the one of median wall (its
    successes and sources), with every wall: one slow first call does not set the rate."""
    import types

    import gadget_jax
    from experiments.bench import plan as bench_plan

    calls = []

    def fake_plan_batch(robot, scenes, q_start, q_goal, *, time_budget, **kw):
        k = len(calls)
        calls.append(time_budget)
        time.sleep({1: 0.30, 2: 0.02, 3: 0.10}.get(k, 0.0))  # warm call 0, then timed calls of 0.30, 0.02, 0.10 s
        ok = k != 3  # the median call (0.10 s) fails one query: its successes are the ones reported
        return [types.SimpleNamespace(success=ok or i, source="diffusion", status=types.SimpleNamespace(name="SUCCESS"),
                                      timings={"total_s": 0.1, "sample_s": 0.05}) for i in range(len(scenes))]

    monkeypatch.setattr(gadget_jax, "plan_batch", fake_plan_batch)
    p = types.SimpleNamespace(scene=None, q_start=None, q_goal=None, allowed_contacts=())
    out = bench_plan.run_plan_batches(None, None, None, None, [("spheres", 0, p)], [2], repeats=3)
    row = out["2"]
    assert calls == [0.05, 20.0, 20.0, 20.0] and len(row["walls_s"]) == 3
    assert row["wall_s"] == sorted(row["walls_s"])[1] and 0.09 < row["wall_s"] < 0.25
    assert row["successes"] == 1 and row["plans_per_s"] == pytest.approx(1 / row["wall_s"])
