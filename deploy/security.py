"""Security on the bus: a run's certificates (``zforce certs``) and the router's access control.

Terms:
- **role certificate**: ``DIR/<role>.pem`` + ``DIR/<role>.key``, signed by the run's CA
  (``DIR/ca.pem``), the role in its common name (CN), the hosts it may serve from as subject
  alternative names. Roles: ``router``, ``learner``, ``recorder``, ``actor``, and optionally
  ``actor-<name>`` (one actor incarnation, whose puts the ACL pins to its own name).
- **subject**: what Zenoh's ACL matches a link by; here the CN of the certificate the other end
  presented over mutual TLS (``cert_common_names``), or its user name with usrpwd (``usernames``).
- **rule table**: :func:`role_rules`, what each role may send into the router (ingress) and
  receive from it (egress), per Zenoh message type; everything else is denied.

The CA's private key is never written: nobody holding the folder can issue a certificate. To add
a host or an actor, make a new folder (and restart the run with it).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path
from typing import Iterable, Sequence

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from zforce.common.bus import TLS_ROLES, BusSecurityError, certificate_common_name
from zforce.common.topics import ROOT

DEFAULT_HOSTS = ("localhost", "127.0.0.1")
ACTOR_PREFIX = "actor-"   # actor-<name>: a certificate for one actor incarnation
VALID_DAYS = 365


# ------------------------------------------------------------------------------- certificates
def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "zforce"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _alt_names(hosts: Sequence[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for host in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            out.append(x509.DNSName(host))
    return out


def check_hosts(hosts: Sequence[str]) -> list[str]:
    """Host names and IP addresses for the certificates' SANs; BusSecurityError on a bad one."""
    clean = [h.strip() for h in hosts if h.strip()]
    if not clean:
        raise BusSecurityError("--hosts: give at least one host name or IP address")
    for host in clean:
        try:
            ipaddress.ip_address(host)
        except ValueError:
            labels = host.rstrip(".").split(".")
            if not all(label and len(label) <= 63 and label.replace("-", "").isalnum()
                       and not label.startswith("-") for label in labels):
                raise BusSecurityError(f"--hosts: {host!r} is neither an IP address nor a DNS name") from None
    return clean


def _write(path: Path, data: bytes, mode: int) -> None:
    # Created with its final mode, so a key is never readable by others, not even for a moment.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # O_CREAT's mode is filtered by the umask, and an old file keeps its own


def make_certs(out: Path, hosts: Sequence[str] = DEFAULT_HOSTS, actors: Sequence[str] = (),
               days: int = VALID_DAYS) -> list[Path]:
    """A fresh CA (``out/ca.pem``) and one certificate + key per role, every certificate valid for
    every host. Refuses a folder that already holds a CA: a new CA would orphan the old certificates
    that running processes still use. Returns the files written."""
    out = Path(out)
    hosts = check_hosts(hosts)
    for name in actors:
        if not name or "/" in name or any(c in name for c in "*?#$ ") :
            raise BusSecurityError(f"--actors: {name!r} is not an actor name (one key-expression chunk)")
    if (out / "ca.pem").exists():
        raise BusSecurityError(f"{out / 'ca.pem'} exists: choose an empty --out folder (a new CA would "
                               f"invalidate the certificates made with the old one)")
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name("zforce run CA")
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    written = [out / "ca.pem"]
    _write(written[0], ca.public_bytes(serialization.Encoding.PEM), 0o644)

    for role in (*TLS_ROLES, *(ACTOR_PREFIX + name for name in actors)):
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(_name(role)).issuer_name(ca_name)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                             content_commitment=False, key_encipherment=False,
                                             data_encipherment=False, key_agreement=False,
                                             encipher_only=False, decipher_only=False), critical=True)
                # Every process is both a TLS server (router, a listening peer) and a client.
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(_alt_names(hosts)), critical=False)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        pem, key_path = out / f"{role}.pem", out / f"{role}.key"
        _write(pem, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        _write(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()), 0o600)
        written += [pem, key_path]
    return written


def certificate_names(tls_dir: Path) -> list[str]:
    """The subjects the router's ACL knows, sorted: the four roles always, and every per-name
    actor certificate (CN ``actor-<name>``) whose ``*.pem`` lies in ``tls_dir``. The roles do not
    depend on the folder: a router in a container or pod holds only its own certificate and key
    (and the CA), and an ACL read off that folder alone denied every other role everything."""
    names = set(TLS_ROLES)
    for path in sorted(Path(tls_dir).glob("*.pem")):
        if path.name == "ca.pem":
            continue
        name = certificate_common_name(path)
        if name in TLS_ROLES or name.startswith(ACTOR_PREFIX):
            names.add(name)
    return sorted(names)


def usrpwd_users(path: Path) -> list[str]:
    """The user names of a router's usrpwd dictionary (``user:password`` lines)."""
    try:
        lines = [line.strip() for line in Path(path).read_text().splitlines() if line.strip()]
    except OSError as exc:
        raise BusSecurityError(f"{path}: cannot read the user:password file: {exc.strerror or exc}") from None
    bad = [n for n, line in enumerate(lines, 1) if ":" not in line or line.startswith(":")]
    if bad or not lines:
        raise BusSecurityError(f"{path}: line {bad[0] if bad else 1}: expected user:password")
    return sorted({line.split(":", 1)[0] for line in lines})


# ------------------------------------------------------------------------------- access control
RUN = f"{ROOT}/*"          # any run: the router serves every run that comes through it
# Chunks that begin with "@" are verbatim in Zenoh: no wildcard matches them, so every rule that
# must cover the zenoh_ext internals (<key>/@adv/...) names "@adv" itself.
ADV = "@adv/**"
ANY = ["**", f"**/{ADV}"]

# Zenoh's ACL message types, as its config spells them.
PUT, SUBSCRIBE, QUERYABLE, QUERY, REPLY = "put", "declare_subscriber", "declare_queryable", "query", "reply"
TOKEN, LIVELINESS_QUERY, LIVELINESS_SUBSCRIBE = ("liveliness_token", "liveliness_query",
                                                 "declare_liveliness_subscriber")
# Declarations a role receives are routing metadata: a process must see where the subscribers
# and queryables are to route to them (Zenoh's write-side filtering), and a liveliness query is
# answered with tokens. What data reaches a role is decided by its own declarations (ingress)
# and by the egress put / reply / query rules.
DECLARATIONS = (SUBSCRIBE, QUERYABLE, TOKEN)


def _advanced(*keys: str) -> list[str]:
    """Keys and their zenoh_ext internals: an advanced publisher's cache queryable, liveliness
    token and heartbeat, an advanced subscriber's token, heartbeat subscriber and queries, all
    under ``<key>/@adv/...``."""
    return [k for key in keys for k in (key, f"{key}/{ADV}")]


def role_rules(role: str) -> dict[str, dict[str, list[str]]]:
    """What ``role`` (a certificate CN) may send (ingress) and receive (egress), per Zenoh message
    type, as key expressions; empty for a name that is no role. ``actor-<name>`` is an actor
    pinned to its own name; ``actor`` may use any name (a CN cannot tell two actors apart)."""
    declarations = {kind: list(ANY) for kind in DECLARATIONS}
    if role == "actor" or role.startswith(ACTOR_PREFIX):
        me = "*" if role == "actor" else role[len(ACTOR_PREFIX):]
        own = _advanced(f"{RUN}/traj/{me}", f"{RUN}/episodes/{me}")
        internals = [key for key in own if key.endswith(ADV)]
        return {
            "ingress": {
                PUT: [*own, f"{RUN}/stats/actor/{me}"],
                QUERYABLE: [*internals, f"{RUN}/history/traj/{me}"],
                REPLY: [*own, f"{RUN}/history/traj/{me}"],
                TOKEN: [f"{RUN}/alive/actor/{me}", *internals],
                # The recorder's stats: what it has of this actor, at stop; the learner's: its
                # hold (actors/hold.py).
                SUBSCRIBE: [f"{RUN}/weights/*", f"{RUN}/starts", f"{RUN}/stats/recorder/**", f"{RUN}/stats/learner/**"],
                QUERY: [f"{RUN}/weights/*/latest"],
                LIVELINESS_QUERY: [f"{RUN}/alive/recorder/**"],
            },
            "egress": {
                PUT: [f"{RUN}/weights/*", f"{RUN}/starts", f"{RUN}/stats/recorder/**", f"{RUN}/stats/learner/**"],
                REPLY: [f"{RUN}/weights/*/latest"],
                # Queries that reach its queryables: the advanced subscribers' history and
                # recovery queries name every publisher of a segment (traj/**/@adv/...).
                QUERY: [*_advanced(f"{RUN}/traj/**", f"{RUN}/episodes/**"), f"{RUN}/history/traj/{me}"],
                **declarations,
            },
        }
    if role == "learner":
        data = _advanced(f"{RUN}/traj/**", f"{RUN}/episodes/**")
        mine = _advanced(f"{RUN}/weights/**", f"{RUN}/starts")
        return {
            "ingress": {
                PUT: [*mine, f"{RUN}/stats/learner/**"],
                QUERYABLE: mine,
                REPLY: mine,
                TOKEN: [f"{RUN}/alive/learner/*", *mine, *data],  # data: its advanced subscribers' tokens
                SUBSCRIBE: [*data, f"{RUN}/stats/actor/**"],
                QUERY: [*data, f"{RUN}/history/traj/*"],
                LIVELINESS_QUERY: [f"{RUN}/alive/**", *data],
                LIVELINESS_SUBSCRIBE: [f"{RUN}/alive/**", *data],
            },
            "egress": {
                PUT: [*data, f"{RUN}/stats/actor/**"],
                REPLY: [*data, f"{RUN}/history/traj/*"],
                QUERY: mine,
                **declarations,
            },
        }
    if role == "router":
        # Another router of the run (a router per host, linked to the learner's): it forwards its
        # own clients' messages, which its own ACL checked where they entered, so between routers
        # everything passes. The router certificate is therefore as powerful as every role at once.
        everything = _advanced(f"{RUN}/**")
        kinds = (PUT, QUERY, REPLY, *DECLARATIONS, LIVELINESS_QUERY, LIVELINESS_SUBSCRIBE)
        return {flow: {kind: list(everything) for kind in kinds} for flow in ("ingress", "egress")}
    if role == "recorder":
        everything = _advanced(f"{RUN}/**")
        return {
            "ingress": {
                PUT: [f"{RUN}/stats/recorder/**"],
                # Its own token, and its advanced subscribers' (<segment>/**/@adv/sub/...).
                TOKEN: [f"{RUN}/alive/recorder/*", f"{RUN}/**/{ADV}"],
                SUBSCRIBE: everything, QUERY: everything,
                LIVELINESS_QUERY: everything, LIVELINESS_SUBSCRIBE: everything,
            },
            "egress": {PUT: everything, REPLY: everything, **declarations},
        }
    return {}


def access_control(names: Iterable[str], by: str = "cert_common_names") -> dict:
    """Zenoh's ``access_control`` section for these subjects (certificate CNs, or user names with
    ``by="usernames"``): one subject, one allow rule per flow and message type each, deny by
    default. A name that is no role gets no rule, so is denied everything."""
    rules, subjects, policies = [], [], []
    for name in sorted(set(names)):
        table = role_rules(name)
        if not table:
            continue
        subject = f"subject-{name}"
        subjects.append({"id": subject, by: [name]})
        ids = []
        for flow, kinds in table.items():
            for kind, keys in kinds.items():
                ids.append(f"{name}-{flow}-{kind}")
                rules.append({"id": ids[-1], "messages": [kind], "flows": [flow],
                              "permission": "allow", "key_exprs": list(keys)})
        policies.append({"id": f"policy-{name}", "rules": ids, "subjects": [subject]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
