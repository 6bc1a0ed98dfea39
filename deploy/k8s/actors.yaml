# The actors: replicas is the actor count (`kubectl scale deployment/actor --replicas=N`). Each
# takes its name from its pod's (the downward API); --new-incarnation adds a random suffix, so a
# container restarted in the same pod is a new incarnation and no (actor, seq) repeats.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: actor}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: zforce, app.kubernetes.io/component: actor}
    spec:
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      # Flush the open chunks and wait for the recorder to have them (actor.flush_timeout_s).
      terminationGracePeriodSeconds: 60
      containers:
        - name: actor
          image: zforce:cpu
          args: ["actor", "$(ZFORCE_CONFIG)", "--mode", "client", "--connect", "tls/router:7447",
                 "--tls", "/certs", "--name", "$(POD_NAME)", "--new-incarnation"]
          env:
            - name: POD_NAME
              valueFrom: {fieldRef: {fieldPath: metadata.name}}
            - name: ZFORCE_CONFIG
              valueFrom: {configMapKeyRef: {name: zforce-run, key: ZFORCE_CONFIG}}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
          securityContext: {allowPrivilegeEscalation: false}
          volumeMounts:
            - {name: certs, mountPath: /certs, readOnly: true}
      # The TLS key: root's file in a Secret volume, 0440 with the pod's fsGroup (readable by this
      # pod's user only; a Secret volume's default mode, 0644, lets every user read it).
      volumes:
        - name: certs
          secret: {secretName: zforce-tls-actor, defaultMode: 0440}
