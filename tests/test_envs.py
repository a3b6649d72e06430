"""Task families: shapes, action scaling, rewards recomputed from the state, tasks, splits, limits."""

import gymnasium as gym
import numpy as np
import pytest

import tcmrl
from tcmrl.envs import FAMILIES, get_family
from tcmrl.envs.mujoco_tasks import model_defaults
from tcmrl.errors import ActionError, TaskError, TcmrlError, UnknownFamilyError

ALL = list(FAMILIES)
MUJOCO = ["cheetah-vel", "hopper-rand-params", "walker-rand-params", "ant-goal", "humanoid-dir"]
EXPECTED = {  # SPEC §1 (humanoid: Gymnasium v5 observation, 348 instead of rlkit's 376)
    "point-robot": (2, 2, 20, 100, 80), "sparse-point-robot": (2, 2, 20, 100, 80),
    "sparse-point-robot-pearl": (2, 2, 20, 100, 80),
    "point-robot-wind": (2, 2, 25, 50, 40), "cheetah-vel": (20, 6, 200, 100, 80),
    "hopper-rand-params": (11, 3, 200, 40, 30), "walker-rand-params": (17, 6, 200, 40, 30),
    "ant-goal": (29, 8, 200, 40, 30), "humanoid-dir": (348, 17, 200, 40, 30),
    "humanoid-dir-pearl": (348, 17, 200, 40, 30),
}


@pytest.mark.parametrize("name", ALL)
def test_dimensions_and_split(name):
    fam = get_family(name)
    obs_dim, act_dim, h, n, n_train = EXPECTED[name]
    assert (fam.obs_dim, fam.act_dim, fam.horizon, fam.n_tasks) == (obs_dim, act_dim, h, n)
    assert len(fam.train_tasks) == n_train and len(fam.test_tasks) == n - n_train
    assert sorted(fam.train_tasks + fam.test_tasks) == list(range(n))
    env = fam.make_env(fam.test_tasks[0])
    obs, _ = env.reset(seed=1)
    assert obs.shape == (obs_dim,) and env.observation_space.shape == (obs_dim,)
    assert env.action_space.shape == (act_dim,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, r, term, trunc, _ = env.step(np.zeros(act_dim))
    assert obs.shape == (obs_dim,) and np.isfinite(r)


@pytest.mark.parametrize("name", ALL)
def test_determinism_same_seed(name):
    a, b = get_family(name, seed=3), get_family(name, seed=3)
    c = get_family(name, seed=4)
    assert a.train_tasks == b.train_tasks and a.test_tasks == b.test_tasks
    for i in (0, a.n_tasks - 1):
        for k, v in a.task_params(i).items():
            np.testing.assert_array_equal(v, b.task_params(i)[k])
    assert any(not np.allclose(a.task_params(0)[k], c.task_params(0)[k]) for k in a.task_params(0))
    # Same env seed and actions -> the same trajectory.
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (15, a.act_dim))
    trajs = []
    for fam in (a, b):
        env = fam.make_env(2)
        obs = [env.reset(seed=11)[0]]
        for act in actions:
            o, r, term, trunc, _ = env.step(act)
            obs.append(np.append(o, r))
            if term:
                break
        trajs.append(obs)
    assert len(trajs[0]) == len(trajs[1])
    for x, y in zip(*trajs):
        np.testing.assert_array_equal(x, y)


def test_global_numpy_state_not_used():
    np.random.seed(0)  # noqa: NPY002  (the point: global state must not matter)
    p1 = get_family("cheetah-vel").task_params(5)
    np.random.seed(123)  # noqa: NPY002
    p2 = get_family("cheetah-vel").task_params(5)
    np.testing.assert_array_equal(p1["velocity"], p2["velocity"])


def test_interpolate_split_is_evenly_spaced():
    fam = get_family("cheetah-vel", split="interpolate")
    v = np.array([fam.task_params(i)["velocity"][0] for i in fam.test_tasks])
    train_v = np.array([fam.task_params(i)["velocity"][0] for i in fam.train_tasks])
    assert train_v.min() < v.min() and v.max() < train_v.max()
    ranks = np.searchsorted(np.sort(np.append(v, train_v)), np.sort(v))
    assert np.all(np.diff(ranks) >= 4)  # ~every 5th task by velocity


# -- point robots ------------------------------------------------------------------------------


def _run_point(name, task, actions):
    fam = get_family(name)
    env = fam.make_env(task)
    env.reset(seed=0)
    return fam, env, [env.step(a) for a in actions]


def test_point_robot_reward_and_dynamics():
    rng = np.random.default_rng(1)
    acts = rng.uniform(-1.5, 1.5, (20, 2))  # some out of range: clipped to [-1, 1]
    fam, env, out = _run_point("point-robot", 7, acts)
    goal = fam.task_params(7)["goal"]
    assert np.isclose(np.linalg.norm(goal), 1.0) and 0 <= np.arctan2(goal[1], goal[0]) <= np.pi
    pos = np.zeros(2)
    for a, (obs, r, term, _trunc, _) in zip(acts, out):
        pos = pos + 0.1 * np.clip(a, -1, 1)
        np.testing.assert_allclose(obs, pos, atol=1e-6)
        assert r == pytest.approx(-np.sqrt(((pos - goal) ** 2).sum()))
        assert not term
    assert out[-1][3] is True and not any(o[3] for o in out[:-1])  # truncated exactly at H = 20


@pytest.mark.parametrize("name,inside", [("sparse-point-robot", lambda d: 1 - d / 0.2),
                                         ("sparse-point-robot-pearl", lambda d: 1 - d)])
def test_sparse_point_robot_reward(name, inside):
    from tcmrl.envs import paper_family

    fam = get_family(name)
    assert paper_family(name) == "sparse-point-robot"
    assert fam.task_params(3)["goal"].tolist() == get_family("sparse-point-robot").task_params(3)["goal"].tolist()
    goal = fam.task_params(3)["goal"]
    env = fam.make_env(3)
    env.reset(seed=0)
    # Walk straight to the goal: 10 steps of 0.1 along the goal direction reach it exactly.
    seen_inside = False
    for _ in range(12):
        obs, r, _, _, info = env.step(goal)
        d = np.linalg.norm(obs - goal)
        assert r == pytest.approx(inside(d) if d <= 0.2 else 0.0, abs=1e-6)
        assert info["dense_reward"] == pytest.approx(-d, abs=1e-6)
        seen_inside |= r > 0
    assert seen_inside


def test_wind_shifts_dynamics():
    fam = get_family("point-robot-wind")
    w = fam.task_params(4)["wind"]
    assert np.all(np.abs(w) <= 0.05)
    env = fam.make_env(4)
    env.reset(seed=0)
    obs, r, *_ = env.step(np.array([0.5, -0.2]))
    np.testing.assert_allclose(obs, 0.1 * np.array([0.5, -0.2]) + w, atol=1e-6)
    assert r == pytest.approx(-np.linalg.norm(obs - np.array([1.0, 0.0])), abs=1e-6)
    assert fam.horizon == 25


def test_task_switching_changes_reward():
    env = get_family("point-robot").make_env(0)
    env.reset(seed=0)
    env.unwrapped.set_task({"goal": np.array([0.0, 1.0])})
    _, r1, *_ = env.step(np.array([0.0, 1.0]))
    env.reset(seed=0)
    env.unwrapped.set_task({"goal": np.array([1.0, 0.0])})
    _, r2, *_ = env.step(np.array([0.0, 1.0]))
    assert r1 == pytest.approx(-0.9) and r2 == pytest.approx(-np.sqrt(1 + 0.01))


@pytest.mark.parametrize("name", ["point-robot", "sparse-point-robot", "sparse-point-robot-pearl", "point-robot-wind"])
def test_point_vector_env_matches_single_envs(name):
    fam = get_family(name)
    ids = fam.test_tasks[:5]
    venv = fam.make_vector_env(ids)
    envs = [fam.make_env(i) for i in ids]
    vo, _ = venv.reset(seed=0)
    so = np.stack([e.reset(seed=0)[0] for e in envs])
    np.testing.assert_array_equal(vo, so)
    rng = np.random.default_rng(2)
    for t in range(fam.horizon):
        a = rng.uniform(-1, 1, (len(ids), 2))
        vo, vr, vterm, vtrunc, vinfo = venv.step(a)
        outs = [e.step(a[i]) for i, e in enumerate(envs)]
        np.testing.assert_allclose(vr, [o[1] for o in outs], atol=1e-9)
        np.testing.assert_array_equal(vtrunc, [o[3] for o in outs])
        last = np.stack([o[0] for o in outs])
        if t == fam.horizon - 1:
            np.testing.assert_allclose(np.stack(vinfo["final_obs"]), last, atol=1e-6)
            np.testing.assert_array_equal(vo, np.zeros_like(vo))  # auto-reset to the start
        else:
            np.testing.assert_allclose(vo, last, atol=1e-6)
        if name.startswith("sparse"):
            np.testing.assert_allclose(vinfo["dense_reward"], [o[4]["dense_reward"] for o in outs])


# -- MuJoCo families ---------------------------------------------------------------------------


def _step_u(env, action):
    u = env.unwrapped
    return u, env.step(action)


def test_cheetah_vel_reward_and_observation():
    fam = get_family("cheetah-vel")
    env = fam.make_env(1)
    env.reset(seed=0)
    u = env.unwrapped
    v_star = fam.task_params(1)["velocity"][0]
    assert 0 <= v_star <= 3
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 6)
        x0 = u.data.qpos[0]
        obs, r, term, trunc, _ = env.step(a)
        v = (u.data.qpos[0] - x0) / 0.05
        assert r == pytest.approx(-abs(v - v_star) - 0.05 * (a ** 2).sum(), rel=1e-9, abs=1e-9)
        np.testing.assert_allclose(obs, np.concatenate([u.data.qpos[1:], u.data.qvel,
                                                        u.data.body("torso").xpos]))
        assert not term


def test_cheetah_time_limit_truncates_not_terminates():
    env = get_family("cheetah-vel").make_env(0)
    env.reset(seed=0)
    flags = [env.step(np.zeros(6))[2:4] for _ in range(200)]
    assert all(not t for t, _ in flags)
    assert [tr for _, tr in flags].index(True) == 199


@pytest.mark.parametrize("name,dt,fs", [("hopper-rand-params", 0.016, 8), ("walker-rand-params", 0.02, 10)])
def test_rand_params_reward_and_termination(name, dt, fs):
    fam = get_family(name)
    env = fam.make_env(0)
    env.reset(seed=0)
    u = env.unwrapped
    assert u.dt == pytest.approx(dt) and u.frame_skip == fs
    rng = np.random.default_rng(0)
    terminated_seen = False
    for _ in range(200):
        a = rng.uniform(-1, 1, fam.act_dim)
        x0 = u.data.qpos[0]
        obs, r, term, trunc, _ = env.step(a)
        assert r == pytest.approx((u.data.qpos[0] - x0) / dt + 1 - 1e-3 * (a ** 2).sum())
        np.testing.assert_allclose(obs, np.concatenate([u.data.qpos[1:], np.clip(u.data.qvel, -10, 10)]))
        z, ang = u.data.qpos[1], u.data.qpos[2]
        if name.startswith("hopper"):
            healthy = z > 0.7 and abs(ang) < 0.2 and np.all(np.abs(u.state_vector()[2:]) < 100)
        else:
            healthy = 0.8 < z < 2.0 and -1 < ang < 1
        assert term == (not healthy)
        if term:
            assert not trunc
            terminated_seen = True
            break
    assert terminated_seen  # random actions make the robot fall well before H


@pytest.mark.parametrize("name", ["hopper-rand-params", "walker-rand-params"])
def test_rand_params_multipliers_in_range_and_applied(name):
    fam = get_family(name)
    env = fam.make_env(0)
    defaults = model_defaults(env.unwrapped.xml)
    bases = {"body_mass": 1.5, "body_inertia": 1.5, "dof_damping": 1.3, "geom_friction": 1.5}
    for i in range(fam.n_tasks):
        p = fam.task_params(i)
        for key, base in bases.items():
            nz = defaults[key] != 0
            ratio = p[key][nz] / defaults[key][nz]
            assert np.all(ratio >= base ** -3 - 1e-12) and np.all(ratio <= base ** 3 + 1e-12), key
            assert np.all(p[key][~nz] == 0)
    # Different tasks: different physics, visible in the same action sequence.
    for i in (0, 1):
        env.unwrapped.set_task(fam.task_params(i))
        np.testing.assert_array_equal(env.unwrapped.model.body_mass, fam.task_params(i)["body_mass"])
    outs = []
    for i in (0, 1):
        e = fam.make_env(i)
        e.reset(seed=5)
        outs.append(np.concatenate([e.step(np.full(fam.act_dim, 0.5))[0] for _ in range(3)]))
    assert not np.allclose(outs[0], outs[1])


def test_ant_goal_reward():
    fam = get_family("ant-goal")
    goal = fam.task_params(2)["goal"]
    assert np.linalg.norm(goal) == pytest.approx(2.0)
    env = fam.make_env(2)
    env.reset(seed=0)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.uniform(-1, 1, 8)
        obs, r, term, _, _ = env.step(a)
        xy = u.data.body("torso").xpos[:2]
        contact = 5e-4 * (np.clip(u.data.cfrc_ext, -1, 1) ** 2).sum()
        assert r == pytest.approx(-np.abs(xy - goal).sum() - 0.1 * (a ** 2).sum() - contact)
        np.testing.assert_allclose(obs, np.concatenate([u.data.qpos, u.data.qvel]))
        assert not term


def test_humanoid_dir_reward_scaling_and_termination():
    fam = get_family("humanoid-dir")
    env = fam.make_env(3)
    env.reset(seed=0)
    u = env.unwrapped
    theta = fam.task_params(3)["direction"][0]
    d = np.array([np.cos(theta), np.sin(theta)])

    def com():
        m = u.model.body_mass[:, None]
        return (m * u.data.xipos).sum(0)[:2] / m.sum()

    a = np.ones(17)
    c0 = com()
    obs, r, term, _, _ = env.step(a * 3.0)  # out of range: clipped to 1 -> ctrl = +0.4
    np.testing.assert_allclose(u.data.ctrl, 0.4)
    impact = min(5e-7 * (u.data.cfrc_ext ** 2).sum(), 10)
    expect = 0.25 * d @ (com() - c0) / u.dt - 0.1 * (0.4 ** 2) * 17 - impact + 5
    assert r == pytest.approx(expect)
    assert term == (not 1.0 < u.data.qpos[2] < 2.0)
    for _ in range(200):
        *_, term, trunc, _ = env.step(-a)
        if term or trunc:
            break
    assert term and not (1.0 < u.data.qpos[2] < 2.0)


def test_humanoid_dir_pearl_weighs_progress_by_the_model_timestep():
    """The variant's progress term is the base's times dt / timestep (= frame_skip 5); the rest is equal."""
    envs = {name: get_family(name).make_env(3) for name in ("humanoid-dir", "humanoid-dir-pearl")}
    actions = np.random.default_rng(1).uniform(-1, 1, (20, 17))
    steps = {}
    for name, env in envs.items():
        env.reset(seed=5)
        steps[name] = [env.step(a)[1:] for a in actions]
    u = envs["humanoid-dir-pearl"].unwrapped
    assert u.dt / u.model.opt.timestep == pytest.approx(5.0)
    base, pearl = steps["humanoid-dir"], steps["humanoid-dir-pearl"]
    for (r, term, trunc, info), (rp, term_p, trunc_p, info_p) in zip(base, pearl):
        assert (term, trunc) == (term_p, trunc_p)
        assert info_p["progress"] == pytest.approx(5.0 * info["progress"])
        assert rp - info_p["progress"] == pytest.approx(r - info["progress"])  # alive, control and impact terms
    assert any(abs(i["progress"]) > 1e-3 for *_, i in base)  # the comparison is not 0 = 0
    assert get_family("humanoid-dir-pearl").task_params(3) == get_family("humanoid-dir").task_params(3)


def test_action_scaling_maps_onto_ctrlrange():
    env = get_family("humanoid-dir").make_env(0)
    env.reset(seed=0)
    env.step(-np.ones(17))
    np.testing.assert_allclose(env.unwrapped.data.ctrl, -0.4)
    env.step(np.zeros(17))
    np.testing.assert_allclose(env.unwrapped.data.ctrl, 0.0, atol=1e-12)


@pytest.mark.parametrize("name", ["cheetah-vel", "hopper-rand-params"])
def test_mujoco_vector_env_matches_single_envs(name):
    fam = get_family(name)
    ids = fam.train_tasks[:3]
    venv = fam.make_vector_env(ids)
    envs = [fam.make_env(i) for i in ids]
    vo, _ = venv.reset(seed=10)
    so = np.stack([e.reset(seed=10 + k)[0] for k, e in enumerate(envs)])
    np.testing.assert_allclose(vo, so)
    rng = np.random.default_rng(0)
    alive = np.ones(len(ids), bool)
    for _ in range(30):
        a = rng.uniform(-1, 1, (len(ids), fam.act_dim))
        vo, vr, vterm, vtrunc, vinfo = venv.step(a)
        for k, e in enumerate(envs):
            if not alive[k]:
                continue
            o, r, term, trunc, _ = e.step(a[k])
            assert vr[k] == pytest.approx(r) and vterm[k] == term
            np.testing.assert_allclose(vinfo["final_obs"][k] if term else vo[k], o)
            alive[k] = not term


def test_gym_registration():
    p = get_family("cheetah-vel").task_params(0)
    env = gym.make("tcmrl/CheetahVel-v0", task=p)
    assert env.spec.max_episode_steps == 200
    assert env.unwrapped.task["velocity"][0] == p["velocity"][0]


# -- bad input --------------------------------------------------------------------------------


def test_bad_input_errors():
    with pytest.raises(UnknownFamilyError, match="unknown family 'cheetah'"):
        get_family("cheetah")
    fam = get_family("point-robot")
    with pytest.raises(TaskError, match="out of range"):
        fam.task_params(100)
    with pytest.raises(TaskError, match="out of range"):
        fam.make_vector_env([0, -1])
    env = fam.make_env(0)
    env.reset(seed=0)
    with pytest.raises(ActionError, match=r"shape \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ActionError, match="NaN"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(TaskError, match="'goal' has shape"):
        env.unwrapped.set_task({"goal": np.zeros(3)})
    with pytest.raises(TaskError, match="missing"):
        get_family("hopper-rand-params").make_env(0).unwrapped.set_task({"body_mass": np.ones(5)})
    with pytest.raises(ActionError):
        fam.make_vector_env([0, 1]).step(np.zeros((3, 2)))
    assert issubclass(UnknownFamilyError, TcmrlError) and tcmrl.TcmrlError is TcmrlError


def test_cli_envs_and_errors(capsys):
    from tcmrl.cli import main

    assert main(["envs", "--family", "point-robot", "--seconds", "0.05"]) == 0
    out = capsys.readouterr().out
    assert "point-robot" in out and "80/20" in out
    assert main(["envs", "--family", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown family 'nope'" in err[0]
