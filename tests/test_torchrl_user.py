"""A TorchRL user's stock PPO on gtfp's ``CrowdNavEnv``, as they write it: specs checked, a ``Collector``, GAE,
``ClipPPOLoss`` with one ``set_keys`` for the robot's nested action, a replay buffer of minibatches."""
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs.utils import check_env_specs
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from gtfp.envs import CrowdNavEnv


def observe(robot_pos, robot_vel, goal, humans_pos, humans_vel):
    """``[*B, 26]``: the robot's state, its goal and the five humans relative to it."""
    return torch.cat([robot_pos, robot_vel, goal - robot_pos, (humans_pos - robot_pos.unsqueeze(-2)).flatten(-2),
                      humans_vel.flatten(-2)], -1)


def test_a_stock_ppo_trains_on_crowdnav_env():
    torch.manual_seed(0)
    env = CrowdNavEnv(num_envs=8, seed=0, compile_step=False)
    check_env_specs(env)
    action_spec = env.action_spec["robot", "action"]
    obs = TensorDictModule(observe, in_keys=[("robot", "position"), ("robot", "velocity"), ("robot", "goal"),
                                             ("humans", "position"), ("humans", "velocity")], out_keys=["observation"])
    policy_net = TensorDictModule(nn.Sequential(nn.Linear(26, 64), nn.Tanh(), nn.Linear(64, 4), NormalParamExtractor()),
                                  in_keys=["observation"], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(TensorDictSequential(obs, policy_net), in_keys=["loc", "scale"],
                               out_keys=[("robot", "action")], distribution_class=TanhNormal,
                               distribution_kwargs={"low": action_spec.space.low[0], "high": action_spec.space.high[0]},
                               return_log_prob=True, spec=env.full_action_spec)
    critic = TensorDictSequential(obs, ValueOperator(nn.Sequential(nn.Linear(26, 64), nn.Tanh(), nn.Linear(64, 1)),
                                                     in_keys=["observation"]))
    loss = ClipPPOLoss(actor, critic, entropy_coeff=1e-3)
    loss.set_keys(action=("robot", "action"))
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=critic, average_gae=True)
    optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
    collector = Collector(env, actor, frames_per_batch=256, total_frames=256 * 2)
    rb = ReplayBuffer(storage=LazyTensorStorage(256), sampler=SamplerWithoutReplacement(), batch_size=64)
    before = [p.clone() for p in actor.parameters()]
    for batch in collector:
        advantage(batch)
        assert batch["advantage"].shape == batch["next", "reward"].shape
        assert torch.isfinite(batch["advantage"]).all()
        rb.extend(batch.reshape(-1))
        for sample in rb:
            out = loss(sample)
            total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
            assert torch.isfinite(total)
            optim.zero_grad()
            total.backward()
            optim.step()
    collector.shutdown()
    assert any(not torch.equal(a, b) for a, b in zip(before, actor.parameters()))
