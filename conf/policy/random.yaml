# Both players uniform over their actions.
name: random
