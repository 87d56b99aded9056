"""The application layer: the block pipeline and its stages, the process launcher, the summary,
and the `hil` command with its subcommand handlers. It may import every layer below it
(the roles in actors/, learner/, rewards/, resets/, operator/, budgets/, and the core in
hil/); nothing below imports it."""
