# The job's logging (lazyq_torch/logs.py): the console shows each message as a print would
# (below WARNING on stdout, WARNING and above on stderr); <job dir>/lazyq.log keeps every record
# with its time, logger and level, a failed job's traceback included.
version: 1
formatters:
  console:
    format: "%(message)s"
  file:
    (): lazyq_torch.logs.FileFormatter
    fmt: "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
filters:
  stdout:
    (): lazyq_torch.logs.ConsoleFilter
    below: WARNING
  stderr:
    (): lazyq_torch.logs.ConsoleFilter
handlers:
  stdout:
    class: logging.StreamHandler
    formatter: console
    filters: [stdout]
    stream: ext://sys.stdout
  stderr:
    class: logging.StreamHandler
    formatter: console
    filters: [stderr]
    level: WARNING
    stream: ext://sys.stderr
  file:
    class: logging.FileHandler
    formatter: file
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [stdout, stderr, file]
disable_existing_loggers: false
