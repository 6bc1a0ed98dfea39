# What every role runs: the preset (or a TOML file in the image) and the run folder on the volume.
apiVersion: v1
kind: ConfigMap
metadata:
  name: zforce-run
  labels: {app.kubernetes.io/name: zforce}
data:
  ZFORCE_CONFIG: reacher-ppo
  ZFORCE_RUN_DIR: /runs/reacher-ppo
