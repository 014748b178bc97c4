"""The actor process: fetch weights over Zenoh, sample scenes, plan, score per token, publish rollouts.
`python -m actors --n N`. Process code only; the method lives in magnified/."""
