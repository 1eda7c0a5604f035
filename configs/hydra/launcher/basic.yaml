# Hydra's sequential launcher: jobs of a sweep run one after another in this process (hydra's default).
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
