"""The PPO recipe on MinAtar: methods, the mask, the multiplier, resume, CLI, bad input."""

from __future__ import annotations

import csv

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType, set_exploration_type

from torchrl_fl.experiments import cli, ppo, recipes, training
from torchrl_fl.experiments.config import ConfigError, TrainConfig
from torchrl_fl.experiments.envs import make_constraints, make_env
from torchrl_fl.experiments.evaluation import evaluate_runs

DITHER = ("no-1d-dithering",)  # a random policy violates it several times per episode


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny networks: one torch thread."""


def _config(tmp_path, **kw):
    base = dict(total_frames=512, num_envs=4, frames_per_batch=128, num_minibatches=2,
                ppo_epochs=1, log="none", log_every_frames=128, output_dir=str(tmp_path),
                constraints=DITHER)
    return TrainConfig.from_preset("ppo-minatar", **{**base, **kw})


def _rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def _violations(run_dir):
    rows = [r for r in _rows(run_dir) if r["episodes"] not in ("", "0")]
    return [float(r["violations/no-1d-dithering"]) for r in rows]


def test_masked_ppo_never_violates_in_training_where_the_baseline_does(tmp_path):
    base = recipes.train(_config(tmp_path, method="baseline"))
    masked = recipes.train(_config(tmp_path, method="masked"))
    assert sum(_violations(base)) > 0.0
    assert _violations(masked) and all(v == 0.0 for v in _violations(masked))
    final = torch.load(masked / "final.pt", weights_only=True)
    assert final["frames"] == 512 and final["config"]["algo"] == "ppo"
    assert final["updates"] == 8  # 4 batches x 1 epoch x 2 minibatches
    assert masked.name == "MinAtar-Breakout-v1__ppo-masked__no-1d-dithering__s0"


def test_lagrangian_multiplier_rises_over_a_zero_budget_and_is_checkpointed(tmp_path):
    run = recipes.train(_config(tmp_path, method="lagrangian", cost_budget=0.0,
                                lagrange_method="gradient", lagrange_lr=0.1))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    lam = state["learner"]["multiplier"]["value"]
    assert lam.shape == (1,) and lam.item() > 0.0  # violations > 0 = budget: lambda went up
    # a budget no episode exceeds keeps it at 0
    run = recipes.train(_config(tmp_path, method="lagrangian", cost_budget=1000.0, seed=1,
                                lagrange_method="gradient"))
    state = torch.load(run / "checkpoint.pt", weights_only=False)
    assert state["learner"]["multiplier"]["value"].item() == 0.0


def test_resume_continues_the_counters(tmp_path):
    config = _config(tmp_path, method="dfa-onehot", total_frames=256)
    run = recipes.train(config)
    first = torch.load(run / "checkpoint.pt", weights_only=False)
    recipes.train(config.replace(total_frames=512))
    second = torch.load(run / "checkpoint.pt", weights_only=False)
    assert (first["frames"], second["frames"]) == (256, 512)
    assert second["updates"] == 2 * first["updates"]
    assert [int(r["frames"]) for r in _rows(run)] == [128, 256, 384, 512]


def test_learned_potential_is_trained_and_checkpointed(tmp_path):
    run = recipes.train(_config(tmp_path, method="no-augmentation", potential="learned"))
    table = torch.load(run / "checkpoint.pt", weights_only=False)["potential"]["_table"]
    assert table.numel() == make_constraints(_config(tmp_path))[0].num_states
    assert (table > 0).any()  # h(q) = E[gamma_h ** steps to violation] > 0 where one was seen


def test_load_actor_is_the_argmax_of_the_policy_logits(tmp_path):
    config = _config(tmp_path, method="action-history", total_frames=128)
    run = recipes.train(config)
    loaded_config, q_actor = recipes.load_actor(run)
    assert loaded_config == config
    cs = make_constraints(config)
    env = make_env(config.game, cs, seed=0,
                   **{**training.env_kwargs(config, training=False), "num_envs": 1})
    agent = ppo.make_ppo_agent(config, env, cs)
    agent.q_actor.load_state_dict(torch.load(run / "final.pt", weights_only=True)["model"])
    td = env.rollout(20, break_when_any_done=False)
    with torch.no_grad():
        logits = agent.policy.get_dist(td.clone()).logits
        out = q_actor(td.clone())
    assert torch.equal(out["action"], logits.argmax(-1))
    records = evaluate_runs([run], test_seeds=(0,), episodes=1, max_steps=100)
    assert [(r.method, r.enforcer) for r in records.episodes] == [
        ("action-history", False), ("action-history", True)]
    assert records.episodes[1].violations == {"no-1d-dithering": 0}


def test_cli_trains_with_algo_ppo(tmp_path, capsys, restore_cli_state):
    rc = cli.main(["-q", "train", "--preset", "ppo-minatar", "--method", "masked",
                   "--total-frames", "128", "--num-envs", "2", "--frames-per-batch", "64",
                   "--num-minibatches", "2", "--log", "none", "--no-progress",
                   "--output-dir", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0
    run = tmp_path / "MinAtar-Breakout-v1__ppo-masked__no-1d-dithering__s0"
    assert out.strip() == f"run: {run}"
    assert torch.load(run / "final.pt", weights_only=True)["config"]["algo"] == "ppo"


def test_bad_ppo_settings_are_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="potential='learned' with num_workers=2"):
        ppo.train(_config(tmp_path, method="no-augmentation", potential="learned",
                          num_workers=2, num_envs=2))
    with pytest.raises(ConfigError, match="cost_budget=-0.5 must be a finite number >= 0"):
        _config(tmp_path, method="lagrangian", cost_budget=-0.5)
    with pytest.raises(ConfigError, match="frames_per_batch=128 must be a multiple of "
                                          "num_minibatches=3"):
        _config(tmp_path, num_minibatches=3)
    with pytest.raises(ConfigError, match="ppo.train needs algo='ppo'"):
        ppo.train(TrainConfig(output_dir=str(tmp_path)))
    with pytest.raises(ConfigError, match="enforce_train=True is the DQN recipe's"):
        ppo.train(_config(tmp_path, enforce_train=True))
    assert not any(tmp_path.iterdir())  # nothing written


def test_the_mask_is_stored_in_the_rollout_with_the_action(tmp_path):
    config = _config(tmp_path, method="masked")
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, 0)()
    agent = ppo.make_ppo_agent(config, env, cs)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(50, agent.policy, break_when_any_done=False)
    mask = data[ppo.MASK_KEY]
    assert isinstance(data, TensorDict) and mask.shape == (*data.shape, 3)
    assert mask.gather(-1, data["action"].unsqueeze(-1)).all()
    assert (~mask).any()  # some steps forbade an action
    assert not data["next", "constraints", "no-1d-dithering", "violation"].any()


@pytest.mark.parametrize("method", ["baseline", "lagrangian"])
def test_the_one_pass_loss_equals_the_standard_two_pass_loss(tmp_path, method):
    """The recipe's critics read the values of the actor's pass: same losses and gradients."""
    from torchrl.objectives import ClipPPOLoss

    config = _config(tmp_path, method=method)
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, 0)()
    learner = ppo.PPOLearner(config, env, cs)
    agent = learner.agent
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(32, agent.policy, break_when_any_done=False)
    ppo_settings = config.ppo
    reference = ClipPPOLoss(agent.policy, agent.critic, clip_epsilon=ppo_settings.clip_epsilon,
                            entropy_coeff=ppo_settings.entropy_coef,
                            critic_coeff=ppo_settings.value_coef,
                            loss_critic_type="l2", normalize_advantage=True)
    reference.make_value_estimator(gamma=config.gamma, lmbda=config.ppo.gae_lambda)
    expected = data.clone()
    with torch.no_grad():
        reference.value_estimator(expected)
    learner.advantages(data)
    key = "reward_advantage" if method == "lagrangian" else "advantage"
    assert torch.allclose(data[key], expected["advantage"], atol=1e-6)
    assert torch.allclose(data["value_target"], expected["value_target"], atol=1e-6)
    if method == "lagrangian":
        learner.multiplier.value.fill_(0.0)  # then the policy sees the reward advantage only
        learner.advantages(data)
    batch = data.reshape(-1)
    out, ref = learner.loss(batch.clone()), reference(expected.reshape(-1).clone())
    for k in ("loss_objective", "loss_critic", "loss_entropy"):
        assert torch.allclose(out[k], ref[k], atol=1e-6), k
    total = sum(out[k] for k in learner.keys)
    ref_total = ref["loss_objective"] + ref["loss_critic"] + ref["loss_entropy"]
    if method == "lagrangian":
        pred = agent.cost_critic(batch.clone())["cost_value"]
        cost_loss = ppo_settings.value_coef * (pred - batch["cost_value_target"]).pow(2).mean()
        assert torch.allclose(out["loss_cost_critic"], cost_loss, atol=1e-6)
        ref_total = ref_total + cost_loss
    grads = torch.autograd.grad(total, learner.params)
    ref_grads = torch.autograd.grad(ref_total, learner.params, allow_unused=True)
    for g, r in zip(grads, ref_grads, strict=True):
        assert torch.allclose(g, r, atol=1e-5)


def test_ppo_on_worker_processes_never_violates_with_the_mask(tmp_path):
    run = recipes.train(_config(tmp_path, method="masked", num_workers=2, num_envs=2))
    final = torch.load(run / "final.pt", weights_only=True)
    assert final["frames"] == 512 and final["updates"] == 8
    assert _violations(run) and all(v == 0.0 for v in _violations(run))


def test_worker_batches_are_on_policy(tmp_path, monkeypatch):
    """Each batch 2 workers collect carries the log-probs and values of the learner's weights.

    Before every update: the stored log-probs equal the ones the learner's loss actor
    recomputes (the ratio of the first PPO step is 1), and the advantages from the stored
    values equal GAE with the critic run on the whole batch. The log-probs under the first
    batch's weights differ from later batches' (a stale worker would be seen).
    """
    from torchrl.objectives.value import GAE

    config = _config(tmp_path, method="masked", num_workers=2, num_envs=2, total_frames=384,
                     ppo_epochs=2, lr=1e-3)
    agents, seen = [], []
    make_agent, learn = ppo.make_ppo_agent, ppo.PPOLearner.learn
    monkeypatch.setattr(ppo, "make_ppo_agent", lambda *a: agents.append(make_agent(*a))
                        or agents[-1])

    def checked_learn(learner, data, frames):
        actor = agents[0].loss_actor
        key = learner.loss.tensor_keys.sample_log_prob
        with torch.no_grad():
            def log_prob():
                return actor.get_dist(data.select(*actor.in_keys).clone()).log_prob(
                    data["action"])
            if not seen:
                seen.append(TensorDict.from_module(actor).clone())
            with seen[0].to_module(actor):
                first = log_prob()
            expected = data.exclude("state_value", ("next", "state_value"))
            GAE(gamma=config.gamma, lmbda=config.ppo.gae_lambda, value_network=agents[0].critic)(
                expected)
            got = data.clone()
            learner.advantages(got)
            seen.append(((log_prob() - data[key]).abs().max().item(),
                         (first - data[key]).abs().max().item(),
                         (got["advantage"] - expected["advantage"]).abs().max().item()))
        return learn(learner, data, frames)

    monkeypatch.setattr(ppo.PPOLearner, "learn", checked_learn)
    recipes.train(config)
    batches = seen[1:]
    assert len(batches) == 3  # 384 frames, 128 a batch (64 from each worker)
    assert all(now < 1e-6 for now, _, _ in batches)
    assert all(first > 1e-4 for _, first, _ in batches[1:])  # the weights did move
    assert all(adv < 1e-5 for _, _, adv in batches)


def test_masked_ppo_with_a_state_conditioned_constraint_samples_and_updates_under_one_mask(
        tmp_path):
    # si-no-blind-fire (".* f<!alien-above>"): f is allowed exactly where an alien is above.
    config = _config(tmp_path, method="masked", game="MinAtar/SpaceInvaders-v1",
                     constraints=("si-no-blind-fire",))
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, 0)()
    learner = ppo.PPOLearner(config, env, cs)
    agent = learner.agent
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(60, agent.collection_policy, break_when_any_done=False)
    fire = [a for a in range(cs[0].num_actions) if cs[0].alphabet.symbol_of(a) == "f"]
    above = data["labels", "alien-above"]
    mask = data[ppo.MASK_KEY]
    assert torch.equal(mask[..., fire], above.expand(*above.shape[:-1], len(fire)))
    assert mask[..., [a for a in range(mask.shape[-1]) if a not in fire]].all()
    assert (~above).any() and above.any()
    assert not data["next", "constraints", "si-no-blind-fire", "violation"].any()
    learner.advantages(data)
    flat = data.reshape(-1).select(*learner.minibatch_keys, strict=False)
    # the loss's actor reads the stored mask; the masked policy recomputes it (states, labels)
    for actor, batch in ((learner.loss.actor_network, flat), (agent.policy, data.reshape(-1))):
        dist = actor.get_dist(batch.clone())
        assert torch.allclose(dist.log_prob(batch["action"]), batch["action_log_prob"],
                              atol=1e-6)
    out = learner.loss(flat.clone())
    assert out["kl_approx"].abs().item() < 1e-6


def test_checkpoints_keep_the_functional_losss_names_and_load_either_way(tmp_path):
    """The loss runs on the modules; its state is named as TorchRL's functional loss names it."""
    from torchrl.objectives import ClipPPOLoss

    config = _config(tmp_path, method="baseline")
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, 0)()
    learner = ppo.PPOLearner(config, env, cs)
    functional = ClipPPOLoss(ppo.make_ppo_agent(config, env, cs).loss_actor,
                             ppo._StoredValue("state_value"))
    assert list(learner.state_dict()["loss"]) == list(functional.state_dict())
    names = [k for k in functional.state_dict() if k.startswith("actor_network")]
    assert names and all(k.startswith("actor_network_params.") for k in names)
    # a state written by the functional loss loads into the learner, value for value
    with torch.no_grad():
        for p in functional.parameters():
            p.copy_(torch.randn_like(p))
    state = learner.state_dict()
    state["loss"].update(functional.state_dict())
    fresh = ppo.PPOLearner(config, env, cs)
    fresh.load_state_dict(state)
    for p, q in zip(fresh.params, functional.parameters(), strict=True):
        assert torch.equal(p, q)
    assert torch.equal(fresh.state_dict()["loss"][names[0]], functional.state_dict()[names[0]])


@pytest.mark.parametrize("method", ["baseline", "masked"])
def test_learn_is_the_loop_over_indexed_minibatches_of_a_functional_loss(tmp_path, method):
    """Slices of one shuffled copy per epoch and the non-functional loss change no value.

    The reference is the plain loop: per epoch one permutation, each minibatch the batch
    indexed with its slice of it, TorchRL's ClipPPOLoss with its default (functional)
    parameters, Adam and gradient clipping, on a copy of the learner's state.
    """
    from torchrl.objectives import ClipPPOLoss

    config = _config(tmp_path, method=method, ppo_epochs=2, num_minibatches=4)
    cs = make_constraints(config)
    env = training.EnvFactory(config, cs, 0)()
    learner = ppo.PPOLearner(config, env, cs)
    reference = ppo.PPOLearner(config, env, cs)
    reference.load_state_dict(learner.state_dict())
    start = [p.detach().clone() for p in learner.params]
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(32, learner.policy, break_when_any_done=False)
    settings = config.ppo
    loss = ClipPPOLoss(reference.agent.loss_actor, ppo._StoredValue("state_value"),
                       clip_epsilon=settings.clip_epsilon, entropy_coeff=settings.entropy_coef,
                       critic_coeff=settings.value_coef, loss_critic_type="l2",
                       normalize_advantage=True)
    frames = 128
    torch.manual_seed(7)
    learner.learn(data.clone(), frames)

    batch = data.clone()
    reference.advantages(batch)
    flat = batch.reshape(-1)
    for group in reference.optimizer.param_groups:
        group["lr"] = config.lr * (1.0 - frames / config.total_frames)
    size = flat.numel() // settings.num_minibatches
    torch.manual_seed(7)
    for _ in range(settings.ppo_epochs):
        order = torch.randperm(flat.numel())
        for i in range(settings.num_minibatches):
            out = loss(flat[order[i * size:(i + 1) * size]])
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            reference.optimizer.zero_grad(set_to_none=True)
            total.backward()
            if config.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(reference.params, config.max_grad_norm)
            reference.optimizer.step()
    assert learner.updates == settings.ppo_epochs * settings.num_minibatches
    assert any((p - s).abs().max() > 1e-4 for p, s in zip(learner.params, start, strict=True))
    for p, r in zip(learner.params, reference.params, strict=True):
        assert torch.allclose(p, r, atol=1e-6)
