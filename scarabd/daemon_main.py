"""`scarab`: the offline toolbox (placeholder until the subcommands land)."""
def main() -> int:
    raise SystemExit("scarab: not built yet")
