# The learner and the recorder: one pod, so both mount the run folder's volume even where it
# is ReadWriteOnce; each container restarts on its own (the learner resumes from the folder).
# Recreate: two learners of one run folder must never overlap.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: zforce-runs
  labels: {app.kubernetes.io/name: zforce}
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests: {storage: 20Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
  labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: learner}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: learner}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      # Drain, checkpoint, write the ledger; the recorder closes its MCAP file.
      terminationGracePeriodSeconds: 120
      containers:
        - name: learner
          image: zforce:cpu
          args: ["learner", "$(ZFORCE_CONFIG)", "--run-dir", "$(ZFORCE_RUN_DIR)", "--mode", "client",
                 "--connect", "tls/router:7447", "--tls", "/certs", "--resume-existing"]
          env: &run-env
            - name: ZFORCE_CONFIG
              valueFrom: {configMapKeyRef: {name: zforce-run, key: ZFORCE_CONFIG}}
            - name: ZFORCE_RUN_DIR
              valueFrom: {configMapKeyRef: {name: zforce-run, key: ZFORCE_RUN_DIR}}
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 8Gi}
          securityContext: {allowPrivilegeEscalation: false}
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: learner-certs, mountPath: /certs, readOnly: true}
        - name: recorder
          image: zforce:cpu
          args: ["record", "$(ZFORCE_CONFIG)", "--run-dir", "$(ZFORCE_RUN_DIR)", "--mode", "client",
                 "--connect", "tls/router:7447", "--tls", "/certs"]
          env: *run-env
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 2Gi}
          securityContext: {allowPrivilegeEscalation: false}
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: recorder-certs, mountPath: /certs, readOnly: true}
      # The TLS key: root's file in a Secret volume, 0440 with the pod's fsGroup (readable by this
      # pod's user only; a Secret volume's default mode, 0644, lets every user read it).
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: zforce-runs}
        - name: learner-certs
          secret: {secretName: zforce-tls-learner, defaultMode: 0440}
        - name: recorder-certs
          secret: {secretName: zforce-tls-recorder, defaultMode: 0440}
