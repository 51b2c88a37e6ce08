"""TLS for the client: one :class:`ssl.SSLContext` for HTTPS (httpx) and WSS (websockets), so
both trust the same certificates: the platform's roots plus the PEM CA bundle ``ca_cert``
(``--ca-cert``, ``$QBATCH_CA_CERT``); and what tells a certificate the client cannot verify,
which no retry mends, apart from a server that is away.
"""

from __future__ import annotations

import ssl
from pathlib import Path
from typing import Optional, Union

from .errors import UntrustedCertificate

#: OpenSSL's verification codes with a fix of their own (``X509_V_ERR_*``).
_EXPIRED = frozenset({9, 10})  # not yet valid, expired
_WRONG_NAME = frozenset({62, 64})  # host name, IP address mismatch


def ssl_context(ca_cert: Optional[Union[str, Path]] = None) -> ssl.SSLContext:
    """The platform's default client context, trusting ``ca_cert``'s certificates too; a file
    that cannot be read or holds no certificate raises :class:`ValueError` naming it."""
    context = ssl.create_default_context()
    if ca_cert is not None:
        path = Path(ca_cert)
        try:
            context.load_verify_locations(cafile=str(path))
        except OSError as e:
            if isinstance(e, ssl.SSLError):
                raise ValueError(f"ca_cert {path}: not a PEM certificate file ({e.reason or e})") from None
            raise ValueError(f"ca_cert {path}: cannot read the file ({e.strerror or e})") from None
    return context


def untrusted(base_url: str, error: BaseException) -> Optional[UntrustedCertificate]:
    """The :class:`UntrustedCertificate` behind ``error`` (searched along its causes), or
    ``None`` when the failure is not a certificate the client refused."""
    seen = set()
    e: Optional[BaseException] = error
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, ssl.SSLCertVerificationError):
            reason = e.verify_message or str(e)
            if e.verify_code in _WRONG_NAME:
                fix = "use a server URL whose host the certificate names, or give the server a certificate for this name"
            elif e.verify_code in _EXPIRED:
                fix = "renew the server's certificate (or check this machine's clock)"
            else:
                fix = "pass --ca-cert FILE (ca_cert=) with the CA that signed it"
            return UntrustedCertificate(base_url, reason, fix)
        e = e.__cause__ or e.__context__
    return None
