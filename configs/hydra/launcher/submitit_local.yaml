# Jobs as local subprocesses through submitit (hydra-submitit-launcher's LocalQueueConf fields).
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.LocalLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 4320          # 3 days: a 1M-step DMControl run on one GPU takes about a day at 5M
cpus_per_task: 2
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 16
nodes: 1
name: ${hydra.job.name}
stderr_to_stdout: false
