#include <stdio.h>
#include <time.h>
#include <immintrin.h>
/* FMA throughput: 10 independent accumulator chains of 8-wide AVX2 FMAs (saturates both FMA
   pipes of a Zen core; two SMT siblings would halve each other's rate). */
int main(void){
  __m256 a[10]; __m256 m=_mm256_set1_ps(0.999999f), c=_mm256_set1_ps(1e-7f);
  for(int i=0;i<10;i++) a[i]=_mm256_set1_ps((float)i);
  struct timespec t0,t1; clock_gettime(CLOCK_MONOTONIC,&t0);
  for(long it=0; it<400000000L; it++){
    for(int i=0;i<10;i++) a[i]=_mm256_fmadd_ps(a[i],m,c);
  }
  clock_gettime(CLOCK_MONOTONIC,&t1);
  float s=0; for(int i=0;i<10;i++){float o[8]; _mm256_storeu_ps(o,a[i]); s+=o[0];}
  printf("%.3f s (%g)\n",(t1.tv_sec-t0.tv_sec)+1e-9*(t1.tv_nsec-t0.tv_nsec), s);
  return 0;
}
