"""The scenario files (TOML), installed as package data: `mjtestbed.scenario.shipped()` lists them."""
