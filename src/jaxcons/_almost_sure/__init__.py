"""Almost-sure analysis: the paper's certified bounds, top Lyapunov exponents, tau_as, regimes."""

from .bounds import AlmostSureBounds as AlmostSureBounds
from .bounds import Bound as Bound
from .bounds import almost_sure_bounds as almost_sure_bounds
from .bounds import m_function as m_function
from .bounds import q_star as q_star
from .bounds import tau_flat as tau_flat
from .bounds import tau_indegree as tau_indegree
from .bounds import tau_lemma1 as tau_lemma1
from .bounds import tau_natural as tau_natural
from .bounds import tau_sharp as tau_sharp
from .bounds import tau_sharp_subgraphs as tau_sharp_subgraphs
from .bounds import tilde_tau_natural as tilde_tau_natural
from .classify import REGIMES as REGIMES
from .classify import Classification as Classification
from .classify import Verdict as Verdict
from .classify import almost_sure_verdict as almost_sure_verdict
from .classify import classify as classify
from .lyapunov import LyapunovResult as LyapunovResult
from .lyapunov import LyapunovScan as LyapunovScan
from .lyapunov import lyapunov_exponent as lyapunov_exponent
from .lyapunov import lyapunov_scan as lyapunov_scan
from .threshold import TauAsResult as TauAsResult
from .threshold import tau_as as tau_as
