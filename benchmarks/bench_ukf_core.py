"""Rough speed of the generic UKF core on the 12-state chain toy model of
tests/test_ukf.py (steps/s after compile). Not a test; run:
    python benchmarks/bench_ukf_core.py [T]
"""
import sys, time
import numpy as np
import endostate  # noqa: F401
import jax, jax.numpy as jnp
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "tests"))
import test_ukf as M
from endostate.estimate import ukf as U

T = int(sys.argv[1]) if len(sys.argv) > 1 else 34000
dt, ytip, ycam, mcam = M.chain_log(0, T, camera=True)
cam = np.where(mcam, ycam, np.nan)
inp2 = U.UKFInputs(jnp.asarray(dt), None, (jnp.asarray(ytip), jnp.asarray(cam)), (None, jnp.asarray(mcam)))
inp1 = U.UKFInputs(jnp.asarray(dt), None, (jnp.asarray(ytip),))

def timeit(fn, reps=3):
    t0 = time.perf_counter(); jax.block_until_ready(fn()); c = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter(); jax.block_until_ready(fn()); ts.append(time.perf_counter() - t0)
    return c, min(ts)

print(f"device={jax.devices()[0].platform} T={T}")
for name, meas, inp in (("tip only", M.CHAIN_MEAS[:1], inp1), ("tip + camera", M.CHAIN_MEAS, inp2)):
    for unroll in (1,):
        for store in (True, False):
            c, t = timeit(lambda: U.ukf_filter(M.CHAIN_PROCESS, meas, M.CHAIN_M0, M.CHAIN_P0, inp,
                                               store_predicted=store, unroll=unroll))
            print(f"endostate {name:13s} unroll={unroll} store_predicted={store!s:5s} "
                  f"first_call_s={c:.2f} run_s={t:.3f} steps_per_s={T / t:,.0f}")
out = U.ukf_filter(M.CHAIN_PROCESS, M.CHAIN_MEAS, M.CHAIN_M0, M.CHAIN_P0, inp2)
c, t = timeit(lambda: U.ukf_smoother(M.CHAIN_PROCESS, out, inp2))
print(f"endostate smoother first_call_s={c:.2f} run_s={t:.3f} steps_per_s={T / t:,.0f}")

# dynamax UKF, same model, tip sensor only (it has one emission model, no masks); dt as input
from dynamax.nonlinear_gaussian_ssm import ParamsNLGSSM, UKFHyperParams, unscented_kalman_filter
R = jnp.asarray(M.R_TIP)
# dynamax takes one Q: use Q at the mean dt (speed comparison only)
params = ParamsNLGSSM(initial_mean=jnp.asarray(M.CHAIN_M0), initial_covariance=jnp.asarray(M.CHAIN_P0),
                      dynamics_function=lambda x, u: M.chain_f(x, u[0], jnp),
                      dynamics_covariance=M.chain_Q(float(np.mean(dt)), jnp),
                      emission_function=lambda x, u: M.tip_h(x, jnp), emission_covariance=R)
dyn = jax.jit(lambda y, u: unscented_kalman_filter(params, y, UKFHyperParams(1.0, 2.0, 0.0), u))
c, t = timeit(lambda: dyn(jnp.asarray(ytip), jnp.asarray(dt)[:, None]))
print(f"dynamax tip only first_call_s={c:.2f} run_s={t:.3f} steps_per_s={T / t:,.0f}")

# filterpy on 1000 steps (tip + camera, the test's loop)
Tf = 1000
t0 = time.perf_counter()
M.filterpy_run(dt[:Tf], ytip[:Tf], ycam[:Tf], mcam[:Tf], U.SigmaPointParams())
tf = time.perf_counter() - t0
print(f"filterpy tip + camera steps={Tf} run_s={tf:.3f} steps_per_s={Tf / tf:,.0f}")

# batch of 27 logs: vmap vs a Python loop of single-log calls
B = 27
batch = jax.tree_util.tree_map(lambda a: jnp.stack([a] * B), inp2)
vf = jax.jit(jax.vmap(lambda i: U.ukf_filter(M.CHAIN_PROCESS, M.CHAIN_MEAS, M.CHAIN_M0, M.CHAIN_P0, i,
                                             store_predicted=False)))
c, t = timeit(lambda: vf(batch), reps=1)
print(f"endostate vmap x{B} store_predicted=False first_call_s={c:.2f} run_s={t:.2f} total_steps_per_s={B * T / t:,.0f}")
def loop():
    return [U.ukf_filter(M.CHAIN_PROCESS, M.CHAIN_MEAS, M.CHAIN_M0, M.CHAIN_P0, inp2, store_predicted=False)
            for _ in range(B)]
c, t = timeit(loop, reps=1)
print(f"endostate loop x{B} store_predicted=False run_s={t:.2f} total_steps_per_s={B * T / t:,.0f}")

from concurrent.futures import ThreadPoolExecutor
def threaded():
    with ThreadPoolExecutor(2) as ex:
        return list(ex.map(lambda _: jax.block_until_ready(U.ukf_filter(
            M.CHAIN_PROCESS, M.CHAIN_MEAS, M.CHAIN_M0, M.CHAIN_P0, inp2, store_predicted=False)), range(B)))
c, t = timeit(threaded, reps=1)
print(f"endostate 2 threads x{B} store_predicted=False run_s={t:.2f} total_steps_per_s={B * T / t:,.0f}")
