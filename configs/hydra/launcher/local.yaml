# Hydra's sequential launcher: jobs of a sweep run one after another in this process (hydra's default),
# named `local` so that it does not shadow hydra's own `hydra/launcher/basic` schema.
_target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
