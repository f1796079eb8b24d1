"""The compensation strategies and baselines as data (docs/compensator.md sections 8-10): every variant in one
compiled batch equals its separate run, each channel's offset lands on its own reference, and only the
stepping variants move the footsteps."""
import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped import pipeline
from jaxbiped.physics import gait
from jaxbiped.study import paths
from jaxbiped.study.variants import VARIANTS, with_variant

NAMES = ("none", "quintic", "z_swing", "x_base", "x_step", "dcm", "step", "dcm_step", "step_timing")


def test_variants_in_one_batch_equal_separate_runs_and_offset_their_channel():
    base = paths.apply_overrides(pipeline.default_params(), {"walk_steps": 2.0, "push.force": 30.0,
                                                            "push.start": 1.5, "push.duration": 0.2})
    rows = [pipeline.canonical(jax.tree_util.tree_map(jnp.asarray, base), jnp.float64) for _ in NAMES]
    rows = [type(r)(**{**r.__dict__, "comp": with_variant(r.comp, n)}) for r, n in zip(rows, NAMES)]
    cfg = pipeline.Config(pipeline.StepConfig(dt=1e-3), n_steps=2200, record_every=10)

    def one(p):
        return pipeline.simulate(cfg, p, pipeline.initial_state(cfg, p), record=lambda s, o: (o, s.comp.stride))[2]

    run = jax.jit(jax.vmap(one))
    stack = lambda rs: jax.tree_util.tree_map(lambda *x: jnp.stack(x), *rs)  # noqa: E731
    batch = run(stack(rows))
    # each variant's run alone: a batch of copies of it, compared in the same lane (the same program; XLA's
    # lanes may round differently, docs/design-notes.md section 9, so lane i is compared with lane i)
    for i, n in enumerate(NAMES):
        sep = run(stack([rows[i]] * len(NAMES)))
        for a, b in zip(jax.tree_util.tree_leaves(sep), jax.tree_util.tree_leaves(batch)):
            np.testing.assert_array_equal(np.asarray(b[i]), np.asarray(a[i]), err_msg=n)
    out, strides = jax.tree_util.tree_map(np.asarray, batch)
    c = base.comp
    wr = jax.jit(jax.vmap(lambda t, st: gait.walk_reference(base.gait, t, base.walk_steps, st, c.t_lock, c.t_shift)))
    for i, n in enumerate(NAMES):
        stride = jax.tree_util.tree_map(lambda x: x[i], strides)
        ref = wr(jnp.asarray(out.t[0]), stride)
        ref_x, ref_z = np.asarray(ref.base_x), np.asarray(ref.base_z)
        moved = np.max(np.abs(out.cmd.footstep[i]))
        if VARIANTS[n]["footstep"] > 0.5:
            assert moved > 0.02, (n, moved)  # the push moved the landing foot
        else:
            assert moved == 0.0, n
        u = out.cmd.comp_u[i]
        dx, dz = out.cmd.base_ref[i][:, 0] - ref_x, out.cmd.base_ref[i][:, 1] - ref_z
        if VARIANTS[n]["kind"] == 0.0:  # no compensator: no offset, the base's path is the (moved) plan
            assert np.max(np.abs(u)) == 0.0
            np.testing.assert_allclose(dx, 0.0, atol=1e-12, err_msg=n)  # (the plan on its own path rounds)
            np.testing.assert_allclose(dz, 0.0, atol=1e-12, err_msg=n)
            if VARIANTS[n]["dcm"] > 0.5:  # the DCM law, not Eq. (6), commands the base's x acceleration
                assert np.max(np.abs(out.cmd.a0[i][:, 0] - out.cmd.a0[0][:, 0])) > 0.1, n
            continue
        assert np.max(np.abs(u)) > 1e-3, n  # the compensator acted
        on_x = VARIANTS[n]["channel"] == 1.0
        np.testing.assert_allclose(dx, u if on_x else 0.0, atol=1e-12, err_msg=n)
        np.testing.assert_allclose(dz, 0.0 if on_x else u, atol=1e-12, err_msg=n)


def test_the_baselines_code_is_static_and_left_out_where_no_run_uses_it():
    """A sweep without dcm or footstep runs compiles the step without the baselines' code
    (``StepConfig.recovery``), one without comp.trigger 3 or comp.sign_rule 1 without the compensator's
    refinements (``StepConfig.refinements``): the same step, less work; a sweep with them compiles it in."""
    import dataclasses

    from jaxbiped.study import runner, spec as specs

    for name, rec, ref in (("sweeps/default.toml", False, False), ("sweeps/strategies.toml", True, False),
                           ("analysis/specs/refinements.toml", False, True)):
        spec = specs.load_spec(name)
        cfg = runner.config(spec, specs.build_params(spec, specs.point_table(spec), slice(None)))
        assert (cfg.step.recovery, cfg.step.refinements) == (rec, ref), name
    p = pipeline.canonical(jax.tree_util.tree_map(jnp.asarray, pipeline.default_params()), jnp.float64)
    cfg = pipeline.Config(pipeline.StepConfig(dt=1e-3), n_steps=1, record_every=1)
    s = pipeline.initial_state(cfg, p)
    s = dataclasses.replace(s, t=jnp.asarray(1.45))  # in step 0's single support, off its reference
    out, flops = {}, {}
    for opts in ((True, True), (False, True), (True, False), (False, False)):
        c = dataclasses.replace(cfg.step, recovery=opts[0], refinements=opts[1])
        step = jax.jit(lambda p, s, c=c: pipeline._step(c, p, s))
        flops[opts] = step.lower(p, s).cost_analysis()["flops"]  # (lowered only: no compile)
        if opts in ((True, True), (False, False)):  # all in, all out: the same step
            new, o = step(p, s)
            out[opts] = (dataclasses.replace(new, comp=dataclasses.replace(new.comp, stride=s.comp.stride)), o)
    for a, b in zip(jax.tree_util.tree_leaves(out[True, True]), jax.tree_util.tree_leaves(out[False, False])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    for opts in ((False, True), (True, False)):  # each option alone leaves work out
        assert flops[False, False] < flops[opts] < flops[True, True], (opts, flops)
