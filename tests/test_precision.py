"""``vln_jax.precision``: a named matmul precision scoped to part of a traced program (the
navigator's forward inside a closed-loop rollout, the DAgger student), checked by name."""

import jax
import jax.numpy as jnp
import pytest

from tests.helpers import dot_precisions
from vln_jax import precision
from vln_jax.config import ConfigError
from vln_jax.eval import closed_loop as cl
from vln_jax.eval.run import EvalConfig


def _mm(a):  # noqa: ANN001, ANN202
    return a @ a


def test_scoped_sets_the_precision_of_the_wrapped_part_only():
    def program(a):  # noqa: ANN001, ANN202
        return _mm(a) + precision.scoped(_mm, "tensorfloat32")(a)

    x = jnp.ones((3, 3))
    assert dot_precisions(jax.make_jaxpr(program)(x)) == {"HIGHEST": 1, "HIGH": 1}  # conftest: highest
    assert precision.scoped(_mm, None) is _mm
    with pytest.raises(ValueError, match=r"matmul_precision='tf32': accepted values are \['highest'"):
        precision.scoped(_mm, "tf32")


def test_agent_init_and_act_traced_at_the_asked_precision():
    agent = cl.Agent("toy", lambda params, ep: _mm(params), lambda params, carry, state, key: _mm(carry))
    x = jnp.ones((3, 3))
    scoped = cl.with_matmul_precision(agent, "tensorfloat32")
    assert dot_precisions(jax.make_jaxpr(scoped.init)(x, None)) == {"HIGH": 1}
    assert dot_precisions(jax.make_jaxpr(lambda c: scoped.act(None, c, None, None))(x)) == {"HIGH": 1}
    assert dot_precisions(jax.make_jaxpr(lambda c: agent.act(None, c, None, None))(x)) == {"HIGHEST": 1}
    assert cl.with_matmul_precision(agent, None) is agent


@pytest.mark.parametrize("kw, msg", [
    ({"matmul_precision": "bf16"}, r"eval\.matmul_precision='bf16': accepted values"),
    ({"matmul_precision": "tensorfloat32", "agent": "random"}, r"eval\.matmul_precision='tensorfloat32': only the navigator"),
])
def test_eval_config_names_a_bad_precision(tmp_path, kw, msg):
    with pytest.raises(ConfigError, match=msg):
        EvalConfig(data=str(tmp_path), checkpoint=str(tmp_path), **kw)
