"""The learner: AEGIS's losses (`losses`), networks (`networks`), diffusion policy (`diffusion`),
action selection (`selection`), the budget transition (`budget`), the agent (`agent`), replay
sampling (`replay`), the training loop (`trainer`) and its hooks (`hooks`), checkpoints
(`checkpoint`, plain dicts of tensors: they name no aegis module), and the device helpers only
the learner uses (`compilation`, `hardware`, `precision_check`).

It may import `aegis.config`, `aegis.data`, `aegis.atomic` and `aegis.errors`, never the oracle,
`aegis.run` or anything above it.
"""
