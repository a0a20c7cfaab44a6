"""Makes the Stable-Baselines3 CartPole policy files beside it: a PPO `MlpPolicy` trained on
gymnasium's CartPole-v1, exported as ONNX (observations -> action logits) and as the policy's
weights in safetensors, with `reference.npz` (observations and the logits Stable-Baselines3 itself
computes for them, and its mean return over 20 episodes). torch and stable-baselines3 are not
evagate dependencies; this ran once, in an environment of its own:

    python -m venv --system-site-packages /tmp/sb3env
    /tmp/sb3env/bin/pip install torch==2.13.0 stable-baselines3==2.9.2
    /tmp/sb3env/bin/python tests/assets/sb3_cartpole/make_assets.py
"""

from pathlib import Path

import gymnasium
import numpy as np
import torch
from safetensors.torch import save_file
from stable_baselines3 import PPO

HERE = Path(__file__).resolve().parent


class Logits(torch.nn.Module):
    """The policy's action logits, as Stable-Baselines3 computes them (no value head)."""

    def __init__(self, policy):
        super().__init__()
        self.extractor, self.action_net = policy.mlp_extractor, policy.action_net

    def forward(self, obs):
        return self.action_net(self.extractor.forward_actor(obs))


def main() -> None:
    torch.manual_seed(0)
    model = PPO("MlpPolicy", "CartPole-v1", seed=0, verbose=0, device="cpu")
    model.learn(total_timesteps=60_000)
    policy = model.policy
    policy.set_training_mode(False)  # Stable-Baselines3's switch to inference mode
    torch.onnx.export(
        Logits(policy),
        torch.zeros(1, 4),
        HERE / "sb3-cartpole.onnx",
        input_names=["obs"],
        output_names=["logits"],
        dynamic_axes={"obs": {0: "N"}, "logits": {0: "N"}},
        opset_version=17,
        dynamo=False,
    )
    save_file(
        {name: tensor.contiguous() for name, tensor in policy.state_dict().items()}, HERE / "sb3-cartpole.safetensors"
    )
    env = gymnasium.make("CartPole-v1")
    returns, observations = [], []
    for episode in range(20):
        obs, _ = env.reset(seed=1000 + episode)
        done, total = False, 0.0
        while not done:
            observations.append(obs)
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(int(action))
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    sample = np.asarray(observations[::50][:64], np.float32)
    with torch.no_grad():
        logits = Logits(policy)(torch.as_tensor(sample)).numpy()
    np.savez(HERE / "reference.npz", obs=sample, logits=logits, mean_return=np.mean(returns))
    print(f"mean undiscounted return over 20 episodes (deterministic): {np.mean(returns):.1f}")


if __name__ == "__main__":
    main()
