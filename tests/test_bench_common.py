"""bench/common.py's kernel-to-scope mapping (bench/profile_env.py splits the env step's GPU time
by MJX stage with it): instruction names of optimised HLO -> innermost jax.named_scope."""
import jax
import jax.numpy as jnp

from bench import common


def test_scopes_of_a_compiled_program():
    def f(x):
        with jax.named_scope("collision"):
            y = jnp.sin(x) * 2.0
        with jax.named_scope("solve"):
            return jnp.cumsum(jnp.cos(y) + x)

    hlo = jax.jit(f).lower(jnp.ones(64)).compile().as_text()
    names = common.hlo_scopes(hlo, {"collision", "solve"})
    assert {"collision", "solve"} <= set(names.values())
    # keys are instruction names with dots and dashes as underscores, as kernels are named
    assert all("." not in k and "-" not in k for k in names)


def test_fusion_without_op_name_takes_its_computations_scope():
    hlo = """
%fused_computation.3 (p: f32[2]) -> f32[2] {
  %p = f32[2]{0} parameter(0)
  %mul.1 = f32[2]{0} multiply(%p, %p), metadata={op_name="jit(f)/step/forward/solve/mul"}
  ROOT %add.1 = f32[2]{0} add(%mul.1, %p), metadata={op_name="jit(f)/step/forward/solve/add"}
}

ENTRY %main.5 (x: f32[2]) -> f32[2] {
  %x = f32[2]{0} parameter(0)
  %loop_add_fusion.2 = f32[2]{0} fusion(%x), kind=kLoop, calls=%fused_computation.3
  ROOT %copy-start.4 = f32[2]{0} copy(%loop_add_fusion.2), metadata={op_name="jit(f)/copy"}
}
"""
    names = common.hlo_scopes(hlo, {"solve", "forward"})
    assert names["loop_add_fusion_2"] == "solve"
    assert names["copy_start_4"] == "(other)"  # an op_name outside every scope
    assert "x" not in names  # no op_name, calls nothing: unmapped
