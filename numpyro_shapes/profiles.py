r"""Galaxy profiles as mixtures of concentric Gaussians (Gaussian, exponential, de Vaucouleurs, Sérsic).

A profile of total flux $S$, size $s$ and ellipticity (distortion) $e$ is

$$
I(\mathbf{x}) = S \sum_k a_k\,\mathcal{N}\big(\mathbf{x};\ \mathbf{x}_c,\ v_k\,s^2\,A(e)\big),
\qquad
A(e) = \frac{1}{\sqrt{1-|e|^2}}\begin{pmatrix} 1+e_1 & e_2 \\ e_2 & 1-e_1 \end{pmatrix},
\qquad \det A = 1,
$$

with amplitudes $a_k \ge 0$, $\sum_k a_k = 1$ and variances $v_k$ in units of $s^2$. $A(e)$ is
GalSim's area-preserving shear by the distortion $e$ (``.shear(e1=e1, e2=e2)``), so **the size
is the half-light radius of the circularised profile**: the tables are fitted to the unit
circular Sérsic profile with half-light radius 1 and are normalised so the *mixture's* own
half-light radius is 1 to rounding, and a shear that keeps area keeps it. ``mixture_image(e, s,
S, profile_mixture("exp"))`` approximates
``galsim.Exponential(half_light_radius=s, flux=S).shear(e1=e1, e2=e2)``; for ``"dev"`` and
``"sersic"``, ``galsim.DeVaucouleurs`` / ``galsim.Sersic(n, half_light_radius=s)``. Its
elliptical half-light isophote has semi-axes $s\,[(1\pm|e|)/(1\mp|e|)]^{1/4}$.

The paper's Gaussian is *not* in this convention: its covariance
$Q(e, r) = (r^2/2)\sqrt{1-|e|^2}\,A(e)$ shrinks in area as $|e|$ grows at fixed $r$. It stays
the default of :func:`~numpyro_shapes.models.galaxy_model` (``profile="gauss"``, ``size`` is the
paper's $r$, rendered by :func:`~numpyro_shapes.render.gaussian_image` exactly as before);
``profile_mixture("gauss")`` is the same Gaussian in the half-light convention,
$v = 1/(2\ln 2)$, equal to the paper's galaxy at
$s = r\sqrt{\ln 2}\,(1-|e|^2)^{1/4}$ (:func:`half_light_radius_of_paper_gaussian`).

A PSF that is a Gaussian mixture (:class:`PSFMixture`, amplitudes $b_j$, covariances $P_j$,
offsets $\mathbf{o}_j$) convolves each galaxy component into
$a_k b_j\,\mathcal{N}(\mathbf{x}_c + \mathbf{o}_j,\ v_k s^2 A(e) + P_j)$: covariances add,
amplitudes multiply. Every component is integrated over the pixels exactly by
:func:`~numpyro_shapes.render.gaussian_image_cov` (same integrator and derivative rules as
:func:`~numpyro_shapes.render.gaussian_image`: ``jit``/``vmap``-able, differentiable to any order).

The tables were fitted by ``tools/fit_profile_mixtures.py`` (objective, residuals:
``docs/realistic.md``); the Sérsic tables on a grid of $n$ are interpolated by a natural cubic
spline in $u = \sqrt{\ln 2n}$ of the log-amplitudes and log-variances, then renormalised to unit
flux and unit half-light radius (so :func:`sersic_mixture` is smooth and differentiable in $n$
for $n > 1/2$; the grid is uniform in $u$, dense near $n = 1/2$ where the best mixture
collapses onto one Gaussian).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ._xla import jit
from .errors import ShapesShapeError, ShapesValueError, check_ellipticity, check_finite, check_positive, is_concrete
from .render import DEFAULT_QUAD_ORDER, _check_shape, gaussian_image_cov, quad_order_for_cov

__all__ = [
    "Mixture",
    "PSFMixture",
    "PROFILES",
    "SERSIC_N_RANGE",
    "profile_mixture",
    "sersic_mixture",
    "bulge_disc_mixture",
    "gaussian_psf",
    "shape_matrix",
    "component_covariances",
    "mixture_image",
    "mixture_quad_orders",
    "mixture_flux_from_peak",
    "check_sersic_n",
    "half_light_radius",
    "half_light_radius_of_paper_gaussian",
]

#: Profile names accepted by :func:`profile_mixture`.
PROFILES = ("gauss", "exp", "dev", "sersic")
#: Sérsic indices the tables cover (inclusive).
SERSIC_N_RANGE = (0.5, 6.0)


class Mixture(NamedTuple):
    """A circular unit profile as concentric Gaussians: ``amplitudes`` $a_k$ (sum 1) and
    ``variances`` $v_k$ (units of the size squared; the size is the half-light radius)."""

    amplitudes: jax.Array  # (K,)
    variances: jax.Array  # (K,)


class PSFMixture(NamedTuple):
    """A PSF as a sum of Gaussians: ``amplitudes`` $b_j$ (``(L,)``, normally summing to 1),
    ``covariances`` $P_j$ (``(L, 2, 2)``, ordered (x, y), units of ``pixel_scale`` squared) and
    ``offsets`` $\\mathbf{o}_j$ (``(L, 2)``, ``(x, y)``, or ``None`` for concentric)."""

    amplitudes: jax.Array
    covariances: jax.Array
    offsets: jax.Array | None = None


# BEGIN TABLES (written by tools/fit_profile_mixtures.py --write; do not edit by hand)
_EXP_AMPLITUDES = (0.0008877673195847013, 0.011301512540603159, 0.07267101745015386, 0.27307866528199787, 0.46206813843923794, 0.17999289896842252)
_EXP_VARIANCES = (0.003288741885448168, 0.024122369619765372, 0.10467407763095381, 0.35396168909330444, 1.023382728326709, 2.6850353256947455)
_DEV_AMPLITUDES = (6.948079409870273e-05, 0.0006674067593951783, 0.003620271030834994, 0.01412597435554084, 0.043138455813859576, 0.10591945464683651, 0.205563935716861, 0.28916593997032447, 0.24652671189015055, 0.09120236902209795)
_DEV_VARIANCES = (7.648975365279916e-07, 1.2947315650637576e-05, 0.00011762433416689126, 0.0008112247216791384, 0.0048642202823642585, 0.027517779589719717, 0.15704045091759716, 0.9642470500989612, 6.70841479791516, 64.48876020862146)
_SERSIC_N = (0.5, 0.5007771366443581, 0.5031158013862377, 0.5070378716455742, 0.5125801889003679, 0.5197951360554578, 0.5287514634138477, 0.539535381502038, 0.5522519450905976, 0.5670267595386934, 0.5840080482795947, 0.6033691290882961, 0.6253113570079957, 0.6500676037859883, 0.6779063577721116, 0.7091365449339737, 0.7441131915106095, 0.783244072549226, 0.8269975189876534, 0.8759115900832011, 0.9306048591020996, 0.9917891098131019, 1.06028430136882, 1.1370362319439098, 1.2231374199134661, 1.3198518289648606, 1.428644194762805, 1.5512148711207285, 1.6895413099017975, 1.845927529593237, 2.0230632232987915, 2.224094521075875, 2.4527088707761413, 2.7132370567648456, 3.01077606343321, 3.351337343479932, 3.7420261114544093, 4.191258604086015, 4.709025897745569, 5.307214935458987, 6.0)
_SERSIC_AMPLITUDES = (
    (1.0797993931372902e-08, 1.343719517525346e-07, 8.253660353479561e-07, 6.633371973449488e-06, 6.423875474226297e-05, 0.0004200261467767879, 0.0030683967178024604, 0.025810356984164867, 0.9641280754434719, 0.006501302045087286),
    (4.879596034369359e-08, 7.568407487900518e-07, 6.9414141804517815e-06, 4.727909096531091e-05, 0.0003108033377669621, 0.0018346346563480117, 0.013023516392851039, 0.855184144828336, 0.10234847356683005, 0.02724340107601301),
    (8.790571052034385e-08, 1.507734666638569e-06, 1.3617603236584073e-05, 8.92649662932096e-05, 0.0005617945496092029, 0.003127787765986996, 0.021496114847754183, 0.7730448965560268, 0.15745613258541666, 0.04420879548529927),
    (1.2857021550619047e-07, 2.2787605223200042e-06, 2.0074133462070362e-05, 0.00013299924213895943, 0.0007722485150412232, 0.004405210345822679, 0.027540180148846162, 0.193766484814383, 0.7157088373375007, 0.057651558132067314),
    (1.7524943347278035e-07, 3.108990924217491e-06, 2.7169661384106374e-05, 0.00017800560228780582, 0.0010138735951803163, 0.005668747197676076, 0.034238749953384454, 0.22401521529281493, 0.6644550837270514, 0.0703998707298633),
    (2.2795191025603545e-07, 3.9943426764342e-06, 3.475653281415051e-05, 0.0002252915413302356, 0.0012663254294268732, 0.006944432054125097, 0.040703584313575264, 0.24720763670775997, 0.6215361692135022, 0.08207758191287955),
    (2.8832829087650517e-07, 4.96309901968869e-06, 4.299805501785915e-05, 0.00027623656837397366, 0.0015352249758374137, 0.008263583687181171, 0.04720917418573067, 0.26459108249858854, 0.5850188386882094, 0.09305760991375042),
    (3.5862775208005623e-07, 6.052908856582103e-06, 5.2153304152333135e-05, 0.0003324874209977613, 0.0018283032112957182, 0.009688724184105695, 0.05389167799343599, 0.2769970453950772, 0.5535675308539405, 0.10363566610038603),
    (4.419263191148902e-07, 7.312508742482645e-06, 6.259130918251775e-05, 0.0003962214756719339, 0.002157953542266469, 0.0112825039783579, 0.060788187008673306, 0.28545506963530454, 0.5258220982020921, 0.11402762041338961),
    (5.420909820510161e-07, 8.800138299334767e-06, 7.476161669267934e-05, 0.0004700615324886038, 0.0025389166180028854, 0.013094127771843838, 0.0677647801132925, 0.29011485428940476, 0.5019519688376518, 0.12398118699134159),
    (6.634505060580458e-07, 1.0576766121171426e-05, 8.913703281000478e-05, 0.0005567855165365033, 0.002982183303122883, 0.015099919972421152, 0.07435586421133873, 0.29171303181055125, 0.48353162598369026, 0.1316602119529021),
    (8.12915481725367e-07, 1.274110538613897e-05, 0.00010648216510613958, 0.0006602892856514994, 0.003498966407354755, 0.017305290650515625, 0.08093070756368494, 0.29454800352899346, 0.46965268923664377, 0.13328401714118202),
    (1.0063344072692893e-06, 1.5526800845450942e-05, 0.00012866553964681202, 0.0007918535124920182, 0.004151045777617818, 0.020067666048525706, 0.0895202013518046, 0.3032465173684363, 0.45522641182735457, 0.12685110543886935),
    (1.2702500027240677e-06, 1.932747568197113e-05, 0.00015895803483476027, 0.0009719716136993168, 0.0050447503142591835, 0.023841327406012774, 0.10125989604979718, 0.31641767911658414, 0.4368988031328867, 0.11538601660624123),
    (1.6387039026565726e-06, 2.4613407210128328e-05, 0.00020090254330945814, 0.001219332831318638, 0.006249707634931435, 0.028739989261214592, 0.11542566521920775, 0.3300710268714828, 0.4152699332808495, 0.10279719024657294),
    (2.1520446417187493e-06, 3.1878942117899484e-05, 0.0002577226782088374, 0.0015477164303525526, 0.007797037773753227, 0.034674972961913735, 0.1308847722304147, 0.3416523864561814, 0.392044064921047, 0.09110729556136891),
    (2.854813955304665e-06, 4.162605210578596e-05, 0.0003324135159009649, 0.0019681900696158967, 0.00969953231710152, 0.041492719627162174, 0.1466695481899747, 0.3501010545189472, 0.36868254719954596, 0.08100951369569029),
    (3.7952767612899514e-06, 5.437209131647537e-05, 0.00042788080262278903, 0.00249006649186516, 0.011957113109984149, 0.04900877189431744, 0.1620322371942842, 0.3552278364922415, 0.3461985032300223, 0.07259942341658449),
    (5.027576752548753e-06, 7.067267929859855e-05, 0.0005470360856519886, 0.003121023442045801, 0.01455780231112666, 0.05702308743604232, 0.1764339952606098, 0.357296407118401, 0.3252054415972509, 0.0657395064928203),
    (6.613703703650747e-06, 9.113212254280543e-05, 0.0006927676028240564, 0.0038666789061833485, 0.017477780669104475, 0.06533204517129418, 0.18951922069788607, 0.35677186447016407, 0.30601929412486367, 0.060222602531433585),
    (8.62380487629199e-06, 0.00011639161111861733, 0.0008677785015415416, 0.004729807011372646, 0.020681367852548052, 0.07373759645499126, 0.2010818050292377, 0.35417666195265796, 0.28875812003205154, 0.05584184774960442),
    (1.1135038927592663e-05, 0.00014710120095646895, 0.0010743547870761207, 0.0057095554721815185, 0.02412186733441054, 0.08205491366484742, 0.21103178363394062, 0.35001483781799625, 0.27341807142542274, 0.052416379624240714),
    (1.4229274639284722e-05, 0.000183881245136552, 0.001314114312844197, 0.006800900626048928, 0.02774348121556084, 0.09011831048612015, 0.21936521914482038, 0.3447364458737463, 0.2599256950170641, 0.04979772280401921),
    (1.7989437876536208e-05, 0.00022727286475615876, 0.0015877441852064971, 0.007994311596353653, 0.031483501204532104, 0.09778356751384298, 0.22613659675341083, 0.3387247907053431, 0.24817464366874398, 0.047869582069934045),
    (2.2492808152305958e-05, 0.00027766072857135683, 0.001894631599035395, 0.00927513424925483, 0.03527279957960368, 0.10492367898839633, 0.23143225735996295, 0.3322978252527225, 0.2380559283835087, 0.04654759105079183),
    (2.779909692689362e-05, 0.00033514885662986184, 0.002232288743281307, 0.010622268551239954, 0.03903354156768919, 0.11141898375102717, 0.23534951760486816, 0.32572042328033257, 0.22948122092541773, 0.04577880762258711),
    (3.392891856644068e-05, 0.0003993514730632775, 0.0025953879544152914, 0.012005507988055247, 0.0426731012197033, 0.11714382821852318, 0.23798723353975088, 0.3192269425407901, 0.22239694125725396, 0.045537776889878326),
    (4.082240173837061e-05, 0.00046900139789979783, 0.002973878747002478, 0.013379514782012979, 0.04606896573790564, 0.12194236093190176, 0.23943911768618226, 0.31305188929070665, 0.21680801437828912, 0.04582643464636077),
    (4.8246441766797546e-05, 0.000541064878805759, 0.0033484760752282594, 0.014667890451472619, 0.049026943458336525, 0.1255644630237663, 0.23975973728234853, 0.30746837731931137, 0.21286577117006755, 0.0467090298988962),
    (5.5608249684009315e-05, 0.0006089948717215177, 0.0036817776870135027, 0.015731865852477732, 0.051203086346624946, 0.1275730011443064, 0.23892363196688182, 0.30282936084552453, 0.2110036075515926, 0.04838906548417291),
    (6.189100474045199e-05, 0.0006625165764779493, 0.003919215776710866, 0.016381429639994238, 0.052165805292447, 0.1275891166267069, 0.23698267244094806, 0.29942450011141175, 0.2116693704077491, 0.051143482122813576),
    (6.699407782085629e-05, 0.0007017835396748243, 0.004069670602462057, 0.0166888823768767, 0.05226877255293174, 0.12668441506868788, 0.2345737283187115, 0.29665449585563497, 0.21365682333683603, 0.054634434270363345),
    (7.22512281662336e-05, 0.0007413679673310479, 0.004220200926378548, 0.017011682738219062, 0.052542598512097465, 0.12645627044137353, 0.2321707856421629, 0.29358220429187365, 0.21507040170996644, 0.05813223654243105),
    (7.7629411418364e-05, 0.0007812533599558697, 0.0043727129651437565, 0.017361803188786575, 0.052982046969852835, 0.12653943631048045, 0.22920814361877803, 0.29049278592943384, 0.2163793475315446, 0.0618048407146055),
    (8.158755709285262e-05, 0.00080696390864316, 0.004452542695626562, 0.017469958726112882, 0.05285273386554376, 0.12547102302012997, 0.22444435462862591, 0.2883877407694724, 0.21949326519640772, 0.06653982963234474),
    (7.890904111863759e-05, 0.0007699190289904692, 0.004208502551954373, 0.016422669868489295, 0.04965463628350726, 0.11832840912100517, 0.2146126100137058, 0.2899432325849059, 0.23037506081527545, 0.07560605069104756),
    (7.132706200599542e-05, 0.0006889558702549645, 0.0037472918548908745, 0.01462371309648485, 0.044519529949333926, 0.10831458802175922, 0.2071519124802447, 0.2909969742277697, 0.24318464403259948, 0.08670106340465616),
    (6.827944283496373e-05, 0.0006536800634652733, 0.003541272889639777, 0.013825103251286896, 0.04233523804831973, 0.10459406010901694, 0.2044459067178059, 0.28747666501338837, 0.2487207055973583, 0.09433908886688386),
    (6.271518614495524e-05, 0.0005968614933929267, 0.003233621074233953, 0.012690593479290298, 0.03930731433886079, 0.09903379903321768, 0.19675586982164137, 0.28250014644424765, 0.2596851844671501, 0.10613389466182026),
    (4.642542601478844e-05, 0.00044017853466728234, 0.0023993955087661086, 0.009551476710762752, 0.030297989113452894, 0.07928097774505208, 0.17026395889969467, 0.28453080265586966, 0.2894437011556791, 0.13374509425004077),
    (4.0860082640793966e-05, 0.0003831756720300097, 0.002094164875018601, 0.00842730696090454, 0.02724115354992958, 0.07339854569712964, 0.16553663375290414, 0.27990216141744223, 0.2970669489186744, 0.14590904907332605),
)
_SERSIC_VARIANCES = (
    (0.0013855544476731902, 0.014145116777506612, 0.08196698576183015, 0.4162340084775549, 0.6852282718295482, 0.7186364002648313, 0.7212335678995037, 0.7213254663962186, 0.7213558838635796, 0.721370863935968),
    (0.0013584140783028857, 0.01205864400022625, 0.044582380351758495, 0.11350497242478148, 0.2508253880087053, 0.44759885370250363, 0.6183467138022108, 0.7219249259687107, 0.7321203018023789, 0.7532075466090152),
    (0.0012951604292845266, 0.00936092727372001, 0.030947053082264087, 0.08123472257704037, 0.18344035857873395, 0.35706969499610525, 0.5436386740430486, 0.7200056942932485, 0.7584784792675335, 0.7730969762271303),
    (0.0011985455789545623, 0.0075675800106070135, 0.024826351089121488, 0.06590221203288706, 0.1508390824178219, 0.3000149746024396, 0.5004888934846287, 0.668810936028728, 0.7475782633819713, 0.788749592265369),
    (0.0010945006417118549, 0.006420226883661228, 0.02119543356135884, 0.05661119032195084, 0.1308480697246159, 0.26595864966522015, 0.4625700405389483, 0.6538102967144382, 0.7625889853560586, 0.8217240963110722),
    (0.0009908582959029242, 0.0055809604984466705, 0.018585087414719512, 0.04994757229327984, 0.11645974901847929, 0.24066612521810601, 0.43189296290684714, 0.6405060509051413, 0.7791938167103086, 0.8601433914859468),
    (0.0008928005638407222, 0.004924029210798318, 0.016545308928917746, 0.044784928931944856, 0.10533632753541852, 0.2206865435574836, 0.406595925808966, 0.6286650006194686, 0.7968628844734411, 0.9037030167161588),
    (0.0008021911865561083, 0.004385880143535477, 0.014874345858615594, 0.04059549331441358, 0.09634477445516769, 0.20445738085178033, 0.38561288722770404, 0.6180575944035671, 0.815132447928938, 0.9522738982869985),
    (0.0007193938309506049, 0.003931738757556529, 0.013467562171418165, 0.0371003221787404, 0.08890404499619202, 0.19112316630105736, 0.3681076507034391, 0.6086100137448058, 0.8336864436169458, 1.0057433097034085),
    (0.0006440216391156959, 0.0035400998148446966, 0.012260165820946791, 0.03412732693150249, 0.08265610447124179, 0.18007317401788295, 0.3532883899989221, 0.5998836445937427, 0.8521112868393826, 1.0646025045977856),
    (0.000575276955901762, 0.003195360020572063, 0.011203494595941943, 0.03155027619127539, 0.07730977293396363, 0.17061509684623036, 0.33998065845810954, 0.5911490324187623, 0.870687440095298, 1.1308246882728263),
    (0.0005130262707066917, 0.002890406551824061, 0.010275350945554072, 0.029304526906811682, 0.07267551080813613, 0.16234545021494845, 0.328144891828038, 0.5841567211629847, 0.8929214875753863, 1.2088981028702792),
    (0.0004585798258221953, 0.002629624438681076, 0.009493514931797835, 0.027450643441328255, 0.06896788006082917, 0.15607991302529733, 0.32033451091132836, 0.5839046585256694, 0.9248746053522412, 1.304731065211997),
    (0.00041276634022407766, 0.0024170137505149635, 0.008879432480744253, 0.026076884839029677, 0.06647561587377808, 0.15258203085621594, 0.3180445523043841, 0.5924939037459531, 0.9692284787964409, 1.4222869576862454),
    (0.0003746496738918278, 0.002246381781644248, 0.00841137769255672, 0.025115843886343713, 0.06499476808232309, 0.15128693302175644, 0.3200063588401024, 0.608202470992608, 1.025350460081887, 1.5641097006731337),
    (0.0003422774267296938, 0.0021049295742423995, 0.00803887608508804, 0.024409620038709813, 0.06410856834753718, 0.15126600884600386, 0.324576468750053, 0.6291219527034176, 1.0925920542659358, 1.7334677645552363),
    (0.0003134348386511103, 0.0019789823490001445, 0.007710921481634899, 0.023810873304127494, 0.06346512267881133, 0.15181627152542765, 0.3306374245234463, 0.6540888808837824, 1.1710198929122124, 1.934930161732794),
    (0.0002863573716807325, 0.0018579900072726728, 0.0073896179041407495, 0.023214731460385305, 0.06282592863107338, 0.15248596485417884, 0.33750770597757074, 0.6824734546573289, 1.2612638558199167, 2.174505987407709),
    (0.0002600485836332456, 0.0017358016920161505, 0.007052379582944332, 0.022557676623312456, 0.06204547987476201, 0.15299976394157563, 0.34477522100208763, 0.7139654053733462, 1.3643947509945795, 2.4598977525755594),
    (0.00023414637861627748, 0.0016098138515555436, 0.006688382754665417, 0.021806076477033653, 0.0610405859744075, 0.15319029816593233, 0.3521790873995022, 0.7484395631740717, 1.481869118152034, 2.8008952365513693),
    (0.00020866570182841637, 0.0014796398067574298, 0.006294261100905754, 0.0209450712494025, 0.059765634570526395, 0.15294997415388503, 0.35953286035015136, 0.7858686972425719, 1.6155077913588667, 3.209912985274582),
    (0.00018380634550106123, 0.0013461377902528966, 0.005871124085132694, 0.019971334244374403, 0.05819740099802102, 0.15220267709232524, 0.3666791959432621, 0.8262681177436167, 1.7675001945240614, 3.7027123516613876),
    (0.00015984207493193142, 0.0012108430509154403, 0.005422850218201172, 0.018889067495387067, 0.05632693576294285, 0.15088877503503764, 0.37346357301278027, 0.8696576544999373, 1.9404254876932783, 4.2993624063490925),
    (0.0001370600242913673, 0.0010756384971432659, 0.004955085080512725, 0.0177076754264331, 0.054154891338537764, 0.1489558813762441, 0.3797138853245402, 0.9160219054344582, 2.1372655974480272, 5.025482810181752),
    (0.00011572254189406963, 0.0009425132921152214, 0.004474428161350778, 0.016439692501524023, 0.05168684198976859, 0.14634772424598388, 0.3852103468256966, 0.9652379382746235, 2.3613477810629053, 5.913746192077981),
    (9.604510433636095e-05, 0.0008133876461329818, 0.0039877621519878795, 0.015098860924898672, 0.04892824316789863, 0.1429898007167997, 0.38964178302507047, 1.0169572640541018, 2.6161699121184805, 7.005625144438004),
    (7.818410936095324e-05, 0.0006899809545647217, 0.00350167714864943, 0.013698270058224259, 0.04587876399053633, 0.13877095360856123, 0.392547531100761, 1.070442894248019, 2.905112236233507, 8.353554739728757),
    (6.222917378401912e-05, 0.0005736881029319169, 0.003021811920271699, 0.012247737313359356, 0.042522537070865694, 0.13350830156017146, 0.39320801852226744, 1.124259383269474, 3.2307899231821056, 10.023281201274674),
    (4.819100995830153e-05, 0.00046538316013127606, 0.0025516350578864535, 0.010748093762145227, 0.038804064045674526, 0.12685573227627925, 0.39035049164657365, 1.175362563565397, 3.5925839801681865, 12.092379214150736),
    (3.600528611074557e-05, 0.00036533322471671005, 0.002091532380116915, 0.009185192564364597, 0.034595909464086715, 0.11816545419700383, 0.38166922904566497, 1.217295050457407, 3.980366823549614, 14.635467996409176),
    (2.565249701318959e-05, 0.00027435694482095657, 0.0016452694176752615, 0.007557039654911113, 0.029793382872727724, 0.10679850826787798, 0.3646706321734033, 1.2412557381734193, 4.373035259825672, 17.71178633944722),
    (1.7457336028279406e-05, 0.0001975060786425019, 0.0012450162881636636, 0.006002460152816695, 0.024872028717786272, 0.09417897531794571, 0.34274793417297855, 1.2524121072205896, 4.782250603906059, 21.493464302732292),
    (1.1541904697553445e-05, 0.00013876111780599304, 0.0009236535724282652, 0.004696335456224395, 0.02056268095760747, 0.08278440697707874, 0.3224599715351633, 1.2668538392670865, 5.259325571409615, 26.356905166181033),
    (7.391069290938257e-06, 9.492502449183296e-05, 0.0006707492169000229, 0.0036164578026586383, 0.01682947462609177, 0.07243875226525688, 0.30259026482298945, 1.2802786191989837, 5.804266323920684, 32.62870920818562),
    (4.490629089961609e-06, 6.194915014669831e-05, 0.00046717165572584873, 0.0026855728658254905, 0.01335734727878233, 0.061765681519437406, 0.2770536495018653, 1.2688793835822847, 6.340008236684276, 40.39893226129358),
    (2.4255606397203746e-06, 3.6062362736398354e-05, 0.00029106041781364473, 0.0017879449090121586, 0.009517811754552121, 0.04724706922412325, 0.22775904036774944, 1.1532730904405226, 6.507398245679554, 48.19324997508731),
    (1.1682444494538774e-06, 1.8784788127476718e-05, 0.00016276170541292318, 0.001071152621982409, 0.006116775341873663, 0.03277199835808213, 0.17487096541961494, 1.0058063214346245, 6.499075333191324, 56.85522614554751),
    (5.648378220573266e-07, 9.923057521214306e-06, 9.331883018040052e-05, 0.000666105238595038, 0.004140664633876893, 0.024385045050861344, 0.1459749322219791, 0.9353763266423372, 6.857691167161735, 70.5085400330527),
    (2.465253720791801e-07, 4.756970532447839e-06, 4.884638192597542e-05, 0.00038058736669965214, 0.0025934164210651856, 0.01690731961050155, 0.11344213431513313, 0.7967894610792854, 6.795563807099683, 84.42293079653237),
    (7.950976273757841e-08, 1.6647778496522142e-06, 1.8466362135166705e-05, 0.0001550359546173843, 0.0011379279342007176, 0.00800444004486893, 0.05867294091611852, 0.49428095387663185, 5.329305927647014, 86.51744951530691),
    (2.884178747842958e-08, 6.60645820019985e-07, 8.055626968332745e-06, 7.460890688514715e-05, 0.0006084662938599636, 0.004822192884932809, 0.041065725138475936, 0.4184801303083973, 5.240212648258123, 105.99750660794079),
)
# END TABLES

_GAUSS_VARIANCE = 1.0 / (2.0 * math.log(2.0))


def _natural_spline_second_derivatives(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """$M_i = y''(t_i)$ of the natural cubic spline through ``(t_i, y_i)`` (``y``: ``(N, m)``)."""
    n = len(t)
    h = np.diff(t)
    a = np.zeros((n, n))
    rhs = np.zeros((n,) + y.shape[1:])
    a[0, 0] = a[-1, -1] = 1.0
    for i in range(1, n - 1):
        a[i, i - 1], a[i, i], a[i, i + 1] = h[i - 1] / 6.0, (h[i - 1] + h[i]) / 3.0, h[i] / 6.0
        rhs[i] = (y[i + 1] - y[i]) / h[i] - (y[i] - y[i - 1]) / h[i - 1]
    return np.linalg.solve(a, rhs)


class _SersicSpline(NamedTuple):
    u: np.ndarray  # (N,) sqrt(log 2n)
    y: np.ndarray  # (N, 2K): log a (mean zero), log v
    m2: np.ndarray  # (N, 2K) second derivatives


def _sersic_spline() -> _SersicSpline:
    u = np.sqrt(np.log(2.0 * np.asarray(_SERSIC_N, float)))
    la = np.log(np.asarray(_SERSIC_AMPLITUDES, float))
    la = la - la.mean(axis=1, keepdims=True)
    y = np.concatenate([la, np.log(np.asarray(_SERSIC_VARIANCES, float))], axis=1)
    return _SersicSpline(u, y, _natural_spline_second_derivatives(u, y))


_SPLINE = _sersic_spline()


def _normalised(amplitudes: jax.Array, variances: jax.Array, newton_steps: int = 5) -> Mixture:
    r"""Scale the variances so the mixture's half-light radius is 1: Newton on
    $F(h) = \sum_k a_k(1 - e^{-h^2/2v_k}) = \tfrac12$ from $h = 1$ (a fixed number of steps:
    traceable and differentiable)."""
    h = jnp.ones((), dtype=jnp.result_type(variances, float))
    for _ in range(newton_steps):
        g = jnp.exp(-0.5 * h * h / variances)
        f = jnp.sum(amplitudes * (1.0 - g)) - 0.5
        df = jnp.sum(amplitudes * g * h / variances)
        h = h - f / df
    return Mixture(amplitudes, variances / (h * h))


def sersic_mixture(n: jax.Array) -> Mixture:
    r"""The Sérsic-$n$ table at any $n \in [0.5, 6]$: natural cubic spline in $u = \sqrt{\ln 2n}$
    of $\log a_k$ (mean removed) and $\log v_k$ through the fitted grid, then
    $a \leftarrow a / \sum a$ and the variances rescaled to unit half-light radius. Pure
    ``jnp``: ``n`` may be traced (``jit``, ``grad``; the derivative is infinite at exactly
    $n = 1/2$); outside the range it extrapolates (:func:`profile_mixture` refuses that).

    Args:
        n: Sérsic index (scalar).

    Returns:
        :class:`Mixture` of 10 components.
    """
    sp = _SPLINE
    t = jnp.sqrt(jnp.log(2.0 * jnp.asarray(n, dtype=jnp.result_type(n, float))))
    i = jnp.clip(jnp.searchsorted(jnp.asarray(sp.u), t) - 1, 0, len(sp.u) - 2)
    t0, t1 = jnp.asarray(sp.u)[i], jnp.asarray(sp.u)[i + 1]
    h = t1 - t0
    a = (t1 - t) / h
    b = 1.0 - a
    y, m2 = jnp.asarray(sp.y), jnp.asarray(sp.m2)
    val = a * y[i] + b * y[i + 1] + ((a**3 - a) * m2[i] + (b**3 - b) * m2[i + 1]) * h * h / 6.0
    k = y.shape[1] // 2
    amp = jax.nn.softmax(val[:k])
    return _normalised(amp, jnp.exp(val[k:]))


def profile_mixture(profile: str, n: float | None = None) -> Mixture:
    r"""The Gaussian-mixture table of a named profile, in units of the half-light radius.

    Args:
        profile: ``"gauss"`` (one component, $v = 1/(2\ln 2)$), ``"exp"`` (Sérsic $n = 1$,
            6 components), ``"dev"`` (de Vaucouleurs, $n = 4$, 10 components) or ``"sersic"``
            (10 components, interpolated in $n$; :func:`sersic_mixture`).
        n: the Sérsic index, for ``profile="sersic"`` only, in :data:`SERSIC_N_RANGE`.

    Returns:
        :class:`Mixture` (float64 arrays when x64 is on).

    Raises:
        ShapesValueError: unknown profile, ``n`` missing or outside ``[0.5, 6]`` for
            ``"sersic"``, or given for another profile.
    """
    if not isinstance(profile, str) or profile not in PROFILES:
        raise ShapesValueError(f"profile must be one of {PROFILES}, got {profile!r}")
    if profile != "sersic":
        if n is not None:
            raise ShapesValueError(f"n (the Sérsic index) applies to profile='sersic' only, got profile={profile!r}, n={n!r}")
        amp, var = {
            "gauss": ((1.0,), (_GAUSS_VARIANCE,)),
            "exp": (_EXP_AMPLITUDES, _EXP_VARIANCES),
            "dev": (_DEV_AMPLITUDES, _DEV_VARIANCES),
        }[profile]
        dtype = jnp.result_type(float)
        return Mixture(jnp.asarray(amp, dtype=dtype), jnp.asarray(var, dtype=dtype))
    check_sersic_n("n", n)
    return sersic_mixture(n)


def check_sersic_n(name: str, n) -> None:
    """Raise unless a concrete Sérsic index lies in :data:`SERSIC_N_RANGE`."""
    lo, hi = SERSIC_N_RANGE
    if n is None:
        raise ShapesValueError(f"{name} (the Sérsic index) must be given for profile='sersic', in [{lo}, {hi}]")
    if not is_concrete(n):
        return
    if np.ndim(n) != 0:
        raise ShapesShapeError(f"{name} must be a scalar Sérsic index, got shape {np.shape(n)}")
    v = float(n)
    if not (lo <= v <= hi):
        raise ShapesValueError(f"{name} (the Sérsic index) must lie in [{lo}, {hi}] (the fitted tables), got {n!r}")


def bulge_disc_mixture(bulge_fraction: jax.Array, bulge_size_ratio: jax.Array = 1.0) -> Mixture:
    r"""de Vaucouleurs bulge + exponential disc with a common centre and ellipticity:
    flux fraction $f$ in the bulge, bulge half-light radius $\rho\,s$ for a disc of
    half-light radius $s$ (the ``size``). The composite's own half-light radius is not $s$
    unless $f = 0$ or $\rho = 1$ and the two profiles share it (they do not; it lies between).

    Args:
        bulge_fraction: $f \in [0, 1]$ (may be traced).
        bulge_size_ratio: $\rho > 0$ (may be traced).

    Returns:
        :class:`Mixture` of 16 components (the dev table's 10, then the exp table's 6).
    """
    if is_concrete(bulge_fraction):
        f = np.asarray(bulge_fraction, float)
        if not (np.all(np.isfinite(f)) and np.all((f >= 0) & (f <= 1))):
            raise ShapesValueError(f"bulge_fraction must lie in [0, 1], got {bulge_fraction!r}")
    check_positive("bulge_size_ratio", bulge_size_ratio)
    dev, exp = profile_mixture("dev"), profile_mixture("exp")
    f = jnp.asarray(bulge_fraction, dtype=dev.amplitudes.dtype)
    rho2 = jnp.asarray(bulge_size_ratio, dtype=dev.amplitudes.dtype) ** 2
    return Mixture(jnp.concatenate([f * dev.amplitudes, (1.0 - f) * exp.amplitudes]),
                   jnp.concatenate([rho2 * dev.variances, exp.variances]))


def gaussian_psf(sigma: jax.Array) -> PSFMixture:
    """A round Gaussian PSF of width ``sigma`` (units of ``pixel_scale``) as a one-component :class:`PSFMixture`."""
    check_positive("sigma", sigma)
    s2 = jnp.asarray(sigma, dtype=jnp.result_type(sigma, float)) ** 2
    return PSFMixture(jnp.ones((1,), s2.dtype), (s2 * jnp.eye(2, dtype=s2.dtype))[None])


def half_light_radius(mixture: Mixture) -> jax.Array:
    r"""Half-light radius of a circular mixture (units of the size): the root of
    $\sum_k a_k (1 - e^{-h^2/2v_k}) = \tfrac12\sum_k a_k$ (bisection then Newton, traceable)."""
    a = jnp.asarray(mixture.amplitudes)
    v = jnp.asarray(mixture.variances)
    half = 0.5 * jnp.sum(a)

    def enclosed(h):
        return jnp.sum(a * -jnp.expm1(-0.5 * h * h / v))

    lo = jnp.zeros((), v.dtype)
    hi = 10.0 * jnp.sqrt(jnp.max(v)) + 10.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = enclosed(mid) < half
        lo, hi = jnp.where(below, mid, lo), jnp.where(below, hi, mid)
    h = 0.5 * (lo + hi)
    for _ in range(3):
        g = jnp.exp(-0.5 * h * h / v)
        h = h - (enclosed(h) - half) / jnp.sum(a * g * h / v)
    return h


def half_light_radius_of_paper_gaussian(e: jax.Array, r: jax.Array) -> jax.Array:
    r"""Size (circularised half-light radius) of the paper's Gaussian $Q(e, r)$:
    $s = r\sqrt{\ln 2}\,(1-|e|^2)^{1/4}$, so ``mixture_image(e, s, S, profile_mixture("gauss"))``
    equals ``gaussian_image(e, r, S)``."""
    e = jnp.asarray(e)
    return jnp.asarray(r) * math.sqrt(math.log(2.0)) * (1.0 - jnp.sum(e**2, axis=-1)) ** 0.25


def shape_matrix(e: jax.Array) -> jax.Array:
    r"""$A(e) = (1-|e|^2)^{-1/2}\begin{pmatrix} 1+e_1 & e_2 \\ e_2 & 1-e_1\end{pmatrix}$, $\det A = 1$
    (GalSim's shear by the distortion $e$), ``(..., 2, 2)`` ordered (x, y)."""
    e = jnp.asarray(e)
    e1, e2 = e[..., 0], e[..., 1]
    k = 1.0 / jnp.sqrt(1.0 - (e1 * e1 + e2 * e2))
    row0 = jnp.stack([k * (1.0 + e1), k * e2], axis=-1)
    row1 = jnp.stack([k * e2, k * (1.0 - e1)], axis=-1)
    return jnp.stack([row0, row1], axis=-2)


def _as_psf(psf) -> PSFMixture | None:
    if psf is None or isinstance(psf, PSFMixture):
        return psf
    if isinstance(psf, Mixture):
        raise ShapesValueError("psf must be a PSFMixture (full covariances) or a Gaussian width, not a galaxy Mixture")
    return gaussian_psf(psf)


def component_covariances(e: jax.Array, size: jax.Array, mixture: Mixture, psf=None):
    r"""Amplitudes ``(M,)``, covariances ``(M, 2, 2)`` and offsets ``(M, 2)`` of the galaxy
    (``K`` components) convolved with the PSF (``L``; ``M = K L``, galaxy-major):
    $a_k b_j$, $v_k s^2 A(e) + P_j$, $\mathbf{o}_j$."""
    a = jnp.asarray(mixture.amplitudes)
    v = jnp.asarray(mixture.variances)
    gal = (v * jnp.asarray(size) ** 2)[:, None, None] * shape_matrix(e)[None]
    psf = _as_psf(psf)
    if psf is None:
        return a, gal, jnp.zeros((a.shape[0], 2), gal.dtype)
    b = jnp.asarray(psf.amplitudes)
    p = jnp.asarray(psf.covariances)
    o = jnp.zeros((b.shape[0], 2), gal.dtype) if psf.offsets is None else jnp.asarray(psf.offsets, gal.dtype)
    k, l = a.shape[0], b.shape[0]
    amps = (a[:, None] * b[None, :]).reshape(k * l)
    covs = (gal[:, None] + p[None, :]).reshape(k * l, 2, 2)
    offs = jnp.broadcast_to(o[None], (k, l, 2)).reshape(k * l, 2)
    return amps, covs, offs


#: :func:`component_covariances` of a batch of galaxies, one compiled program.
_batch_covariances = jit(jax.vmap(component_covariances, in_axes=(0, 0, None, None)))


def mixture_quad_orders(e, size, mixture: Mixture, psf=None, *, pixel_scale: float = 1.0) -> tuple[int, ...]:
    """Per-component Gauss–Legendre orders (:func:`~numpyro_shapes.render.quad_order_for_cov`)
    for concrete ``e`` (``(..., 2)``: the worst of a batch decides) and ``size``."""
    e = np.asarray(e, float).reshape(-1, 2)
    s = np.broadcast_to(np.asarray(size, float).reshape(-1), (e.shape[0],))
    _, covs, _ = _batch_covariances(e, s, jax.tree_util.tree_map(np.asarray, mixture), psf)
    covs = np.asarray(covs)  # (n, M, 2, 2)
    return tuple(quad_order_for_cov(covs[:, j], pixel_scale=pixel_scale) for j in range(covs.shape[1]))


def mixture_flux_from_peak(size: jax.Array, mixture: Mixture, peak: jax.Array = 1.0) -> jax.Array:
    r"""Total flux for a central surface brightness $I_0$ (before any PSF):
    $S = I_0 / \sum_k a_k / (2\pi v_k s^2)$ ($\det A = 1$, so independent of $e$)."""
    a, v = jnp.asarray(mixture.amplitudes), jnp.asarray(mixture.variances)
    s2 = jnp.asarray(size)[..., None] ** 2
    return peak / jnp.sum(a / (2.0 * jnp.pi * v * s2), axis=-1)


def mixture_image(
    e: jax.Array,
    size: jax.Array,
    flux: jax.Array,
    mixture: Mixture,
    *,
    shape: Sequence[int] = (10, 10),
    center: jax.Array | None = None,
    psf: PSFMixture | float | None = None,
    pixel_scale: float = 1.0,
    quad_order: int | Sequence[int] | None = None,
    custom_derivatives: bool = True,
    compute_dtype: str | None = None,
) -> jax.Array:
    r"""Pixel-integrated elliptical Gaussian-mixture galaxy ``image[y, x]``.

    $$P_{yx} = S\sum_{k,j} a_k b_j \int_\text{pixel}
    \mathcal{N}\big(\mathbf{x};\ \mathbf{x}_c + \mathbf{o}_j,\ v_k s^2 A(e) + P_j\big)\, d^2x$$

    (no PSF: one term per galaxy component, $b = 1$, $P = 0$). With ``mixture`` from
    :func:`profile_mixture`, ``size`` $s$ is the circularised half-light radius, as in
    ``galsim.Sersic(n, half_light_radius=s, flux=S).shear(e1=e1, e2=e2)``. Write for one galaxy
    and ``jax.vmap`` for many.

    Args:
        e: ellipticity (distortion) ``(2,)``, ``|e| < 1``.
        size: half-light radius $s$ (> 0), units of ``pixel_scale``.
        flux: total flux $S$ (any finite value).
        mixture: :class:`Mixture` (e.g. ``profile_mixture("exp")``).
        shape: ``(ny, nx)``.
        center: centroid ``(x, y)``, pixel-edge coordinates (units of ``pixel_scale``);
            default the stamp centre.
        psf: ``None``, a Gaussian PSF width (> 0), or a :class:`PSFMixture`.
        pixel_scale: pixel size (> 0).
        quad_order: Gauss–Legendre nodes per pixel (static): one for every component, or one
            per galaxy ⊗ PSF component (galaxy-major). Default: per component from
            :func:`mixture_quad_orders` when ``e`` and ``size`` are concrete, else
            :data:`~numpyro_shapes.render.DEFAULT_QUAD_ORDER` (good to ~1e-10 of the peak for
            components wider than ~0.3 px; narrower ones, e.g. the dev core without a PSF,
            need more: give a fixed ``size`` or ``quad_order``).
        custom_derivatives: as in :func:`~numpyro_shapes.render.gaussian_image`.
        compute_dtype: as in :func:`~numpyro_shapes.render.gaussian_image`.

    Returns:
        ``(ny, nx)`` pixel fluxes (NaN for an invalid galaxy under ``jit``).

    Raises:
        ShapesValueError: |e| >= 1, size <= 0, bad PSF width, non-finite flux, bad ``shape``
            or a ``quad_order`` sequence of the wrong length (concrete arguments).
    """
    ny, nx = _check_shape(shape)
    check_positive("pixel_scale", pixel_scale)
    if not isinstance(mixture, Mixture):
        raise ShapesValueError(f"mixture must be a Mixture (e.g. profile_mixture('exp')), got {type(mixture).__name__}")
    if psf is not None and not isinstance(psf, PSFMixture):
        check_positive("psf", psf)
    if is_concrete(e, size, flux, center):
        check_ellipticity("e", e)
        check_positive("size", size)
        check_finite("flux", flux)
        if np.shape(e) != (2,):
            raise ShapesShapeError(f"e must have shape (2,) for one galaxy (vmap for many), got {np.shape(e)}")
        if quad_order is None and is_concrete(mixture, psf):
            quad_order = mixture_quad_orders(e, size, mixture, psf, pixel_scale=pixel_scale)
    m = len(mixture.amplitudes) * (1 if psf is None or not isinstance(psf, PSFMixture) else len(psf.amplitudes))
    if quad_order is None:
        quad_order = DEFAULT_QUAD_ORDER
    orders = (int(quad_order),) * m if np.ndim(quad_order) == 0 else tuple(int(q) for q in quad_order)
    if len(orders) != m:
        raise ShapesValueError(f"quad_order must be one int or {m} (one per galaxy x PSF component), got {len(orders)}")
    return _mixture_image(e, size, flux, mixture, psf, center, pixel_scale, shape=(ny, nx), orders=orders,
                          custom_derivatives=bool(custom_derivatives), compute_dtype=compute_dtype)


@functools.partial(jit, static_argnames=("shape", "orders", "custom_derivatives", "compute_dtype"),
                   inline_when_traced=True)
def _mixture_image(e, size, flux, mixture, psf, center, pixel_scale, *, shape, orders, custom_derivatives,
                   compute_dtype):
    """:func:`mixture_image` once its arguments are checked, ``orders`` one per component: one
    compiled program per static setting when called on concrete arrays, the same operations
    inline in a traced program."""
    ny, nx = shape
    amps, covs, offs = component_covariances(e, size, mixture, psf)
    c0 = jnp.array([0.5 * nx * pixel_scale, 0.5 * ny * pixel_scale]) if center is None else jnp.asarray(center)
    centers = c0 + offs
    unit = jnp.ones((), dtype=jnp.result_type(covs, float))
    img = None
    # components that share a quadrature order are rendered by one vmapped call
    for order in sorted(set(orders)):
        idx = np.array([i for i, o in enumerate(orders) if o == order])

        def one(cov, cen, order=order):
            return gaussian_image_cov(cov, unit, shape=(ny, nx), center=cen, pixel_scale=pixel_scale, quad_order=order,
                                      custom_derivatives=custom_derivatives, compute_dtype=compute_dtype)

        part = jnp.tensordot(amps[idx], jax.vmap(one)(covs[idx], centers[idx]), axes=(0, 0))
        img = part if img is None else img + part
    e = jnp.asarray(e)
    valid = (jnp.sum(e**2) < 1.0) & (jnp.asarray(size) > 0)
    return jnp.where(valid, flux * img, jnp.nan)
