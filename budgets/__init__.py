"""hil.budgets: the card, meters, keeper, ledger, verdict and report; the arms in budgets/arms/ (README)."""
