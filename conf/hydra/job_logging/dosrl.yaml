# The job's logging (Python's logging.config.dictConfig, as Hydra applies it): everything at
# INFO and above goes to the run's ${hydra.job.name}.log (dosrl.log), together with what the job
# prints (the report, copied there by dosrl/cli/hydra_config.py); the console gets warnings
# only, so a library's INFO (torchrl's "Initialized LazyTensorStorage ...") stays in the file.
# hydra/job_logging=default restores Hydra's (INFO on stdout as well).
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stderr
    level: WARNING
  file:
    class: logging.FileHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false
