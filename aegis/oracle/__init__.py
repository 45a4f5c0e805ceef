"""The exact oracle and its toy tasks: value iteration on finite MDPs (`tabular`, reward side
`tabular_reward`), toy MDPs and their offline datasets (`toy`), the check of learned critics
against the exact answers (`check`) and the oracle's figures (`figures`).

It sits beside the learner: it may import `aegis.learner` (the budget transition, the agent it
checks), `aegis.data`, `aegis.atomic` and `aegis.errors`; the learner never imports it.
"""
