# Local parallel sweep with joblib (hydra-joblib-launcher), one process per job: `-m hydra/launcher=joblib`.
# The fields are those of the plugin's JobLibLauncherConf; n_jobs defaults to 2 here (this machine's cores).
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2
backend: null
prefer: processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
